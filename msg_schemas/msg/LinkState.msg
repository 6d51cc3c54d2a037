# A link as its arbiter (the lower-id end) sees it at the start of a tick.
int32 link
float64 load           # sum of the sizes on it, both directions
float64 ghost_release  # load of ended packets that leaves it this tick
