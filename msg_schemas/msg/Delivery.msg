# A packet that left the network: delivered at its target, or lost (reason says why).
uint32 pid
uint16 slot
uint16 source
uint16 target
uint32 injected_at
uint32 tick
uint32 delay
uint16 hops
string reason            # delivered | ttl | router_down | link_down | overload
uint16 router
