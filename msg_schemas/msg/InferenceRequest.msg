# A router's local neighbourhood for DGN inference: own packets' rows first (n_own),
# then one-hop and two-hop packets. neighbours index rows of this table (-1 = masked).
uint16 SCHEMA_VERSION=2
uint16 schema_version
uint32 obs_version
uint64 request_id
uint16 router
uint32 tick
uint16 n_rows
uint16 n_own
uint16 n_features
uint16 n_neighbours
uint16 n_actions
float32[] features       # n_rows x n_features
int32[] neighbours       # n_rows x n_neighbours
uint8[] action_mask      # n_rows x n_actions, 1 = allowed
uint16[] slots           # n_rows
