# What a router did in a tick: packets that ended there, blocked claims, the policy used.
uint16 SCHEMA_VERSION=8
uint16 schema_version
uint32 tick
uint16 router
Delivery[] ended
uint16[] blocked
uint16 decisions
string policy_name
uint32 policy_version
bool fallback            # shortest-path-with-bandwidth-limit was used (no policy answer in time)
float64 latency_ms       # request to actions
uint16[] holding         # slots of the packets this router holds after the tick (at it or heading to it)
int32[] holding_link     # ... the link each is in transit on (-1: at the router), as holding
uint16[] holding_remaining  # ... its transit ticks left
uint32[] holding_born    # ... the tick it was injected
int32[] links            # the links whose lower-id end this router is, after the tick
float32[] loads          # their loads (sizes on them, both directions), as links (arrays: v4, was LinkState[])
