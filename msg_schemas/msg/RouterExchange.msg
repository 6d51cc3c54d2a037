# What the routers of one process tell their graph neighbours in other processes, on
# /dgn/process_<lowest router>/exchange: every round payload that became ready in one pass
# of the process's work (usually one round of all its routers), as parts. Part i is router
# sender[i]'s payload for round phase[i] of tick[i]; its rows, relayed rows and claims are
# the next n_rows[i], n_relayed[i] and n_claims[i] entries of the arrays below. Every
# array is flat (rclpy copies a primitive array as bytes, a nested message field by field).
uint16 SCHEMA_VERSION=8
uint8 PHASE_OBS=1     # rows: its packets' features (the neighbourhoods come next round)
uint8 PHASE_RELAY=2   # rows with their neighbourhoods, and relayed_*: what its neighbours sent in PHASE_OBS
uint8 PHASE_CLAIMS=3  # claim_*: its packets' claims, each packet as it is before the move
uint16 schema_version
uint32 obs_version
uint16 process              # the sending process's lowest router
uint16 n_features           # columns of features and relayed_features
uint16 n_neighbours         # columns of neighbours (0 when no part is a PHASE_RELAY)
uint16[] sender             # one per part
uint32[] tick
uint8[] phase
uint32[] n_rows
uint32[] n_relayed
uint32[] n_claims
uint16[] slots              # one per row
float32[] features          # rows x n_features, row-major
int32[] neighbours          # PHASE_RELAY rows x n_neighbours: slots of the first K other packets at it or a neighbour, -1: none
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
