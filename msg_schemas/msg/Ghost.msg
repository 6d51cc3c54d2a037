# The load of an ended packet that stays on a link until its transit would have ended.
uint16 slot
int32 link
uint32 release_tick
float64 size
