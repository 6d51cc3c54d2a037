# An operator's request to the clock (dgn-routing fault): signed, and valid once, near its
# issue time (dgn_routing.authority.request_payload).
uint16 SCHEMA_VERSION=8
uint16 schema_version
string kind              # link_down | link_up
int32 link
int32 router
string reason
string network           # the topology it is for
uint8[] nonce            # 16 random bytes: a request is taken once
uint64 issued_ns         # system clock at signing: refused outside the window
string signer
uint8[] signature
