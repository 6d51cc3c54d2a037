# What a router tells its graph neighbours, one message per phase of a tick, on
# /dgn/router_<id>/exchange. Only the fields of the phase are filled.
uint16 SCHEMA_VERSION=6
uint8 PHASE_LINKS=1    # packets (its own) + links (those it arbitrates)
uint8 PHASE_OBS=2      # rows: its packets' observations and neighbourhoods
uint8 PHASE_RELAY=3    # rows: what its neighbours sent in PHASE_OBS (two hops of context)
uint8 PHASE_EVENTS=4   # events for links the receiver arbitrates
uint8 PHASE_GRANTS=5   # grants for the receiver's claims
uint8 PHASE_FORWARD=6  # packets (now heading to packet_to[i]) + ghosts for the arbiters
uint16 schema_version
uint32 obs_version
uint32 tick
uint8 phase
uint16 sender
Packet[] packets
uint16[] packet_to
LinkState[] links
ObservationRow[] rows
LinkEvent[] events
Grant[] grants
Ghost[] ghosts
