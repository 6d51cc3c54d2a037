# One router-tick of experience for the trainer: own packets' rows, what they did,
# what they got. The next observation is the same router's transition of tick + 1.
uint16 SCHEMA_VERSION=8
uint16 schema_version
uint16 router
uint32 tick
uint16 n_rows
uint16 n_features
uint16 n_neighbours
float32[] features
int32[] neighbours
uint16[] slots
uint8[] actions
float32[] rewards
bool[] done
