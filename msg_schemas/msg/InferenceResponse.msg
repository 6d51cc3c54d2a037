# Actions for a request's own packets (0 = stay, k = send on the router's k-th link):
# own[0] actions of the request's routers[0], then own[1] of routers[1], ...
uint16 SCHEMA_VERSION=8
uint16 schema_version
uint64 request_id
uint16 router
uint32 tick
uint8[] actions
string policy_name
uint32 policy_version
string policy_sha256
string error             # non-empty: no actions, the routers fall back
