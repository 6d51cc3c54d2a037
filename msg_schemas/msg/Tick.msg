# The lockstep clock: tick t starts; the packets injected after tick t - 1 come with it.
uint16 SCHEMA_VERSION=8
uint16 schema_version
uint32 tick
Packet[] injected
bool stop
int32[] down_links       # the network's faults from this tick on: cut links ...
int32[] down_routers     # ... and routers that are down (every router applies the same set)
