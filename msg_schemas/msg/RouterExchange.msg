# What a router tells its graph neighbours, one message per round of a tick, on
# /dgn/router_<id>/exchange. Only the fields of the round are filled. Every array is flat
# (rclpy copies a primitive array as bytes, a nested message field by field).
uint16 SCHEMA_VERSION=7
uint8 PHASE_OBS=1     # rows: its packets' features (the neighbourhoods come next round)
uint8 PHASE_RELAY=2   # rows with their neighbourhoods, and relayed_*: what its neighbours sent in PHASE_OBS
uint8 PHASE_CLAIMS=3  # claim_*: its packets' claims, each packet as it is before the move (v7: three rounds)
uint16 schema_version
uint32 obs_version
uint32 tick
uint8 phase
uint16 sender
uint16 n_features           # columns of features and relayed_features
uint16 n_neighbours         # columns of neighbours (PHASE_RELAY; 0 in PHASE_OBS)
uint16[] slots              # one per row
float32[] features          # rows x n_features, row-major
int32[] neighbours          # rows x n_neighbours: slots of the first K other packets at it or a neighbour, -1: none
uint16[] relayed_slots
float32[] relayed_features  # relayed rows x n_features
int32[] claim_link          # the link each claims (one of the sender's)
uint32[] claim_pid
uint16[] claim_slot
uint16[] claim_source
uint16[] claim_target
float64[] claim_size
uint32[] claim_born         # the tick it was injected
uint16[] claim_hops
