uint16 SCHEMA_VERSION=8
uint16 schema_version
uint32 tick
string kind              # router_down | router_up | link_down | link_up | bad_message | fallback
int32 router
int32 link
string reason
uint32 count             # e.g. arrivals refused at entry in this tick (overload)
