# One packet (an agent). A packet in transit belongs to the router it is heading to.
uint32 pid          # serial number of the packet in the network
uint16 slot         # agent index: claims are settled in slot order
uint16 source
uint16 target
float64 size        # share of a link's capacity, in [0, 1)
uint32 injected_at  # tick it was injected (born)
uint16 hops
uint16 remaining    # transit ticks left, 0 at a router
int32 link          # link in transit on, -1 at a router
