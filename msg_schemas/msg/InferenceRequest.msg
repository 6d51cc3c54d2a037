# The local neighbourhoods of one or more routers for DGN inference: the routers of one
# process that are ready to decide ask together (one request, one answer). Router
# routers[i]'s table is rows[i] rows, its own packets' rows first (own[i] of them), then
# one-hop and two-hop packets; the tables follow each other in the arrays, and neighbours
# index rows of their own table (-1 = masked).
uint16 SCHEMA_VERSION=8
uint16 schema_version
uint32 obs_version
uint64 request_id
uint16 router            # the answer goes to /dgn/router_<router>/actions
uint32 tick
uint16[] routers
uint16[] rows
uint16[] own
uint16 n_features
uint16 n_neighbours
uint16 n_actions
float32[] features       # sum(rows) x n_features
int32[] neighbours       # sum(rows) x n_neighbours
uint8[] action_mask      # sum(rows) x n_actions, 1 = allowed
uint16[] slots           # sum(rows)
