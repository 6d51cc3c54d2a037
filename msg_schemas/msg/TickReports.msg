# The tick reports of the routers of one process, sent together (one message a process,
# not one a router). A report of the clock's (the packets lost with a router that died)
# comes alone.
uint16 SCHEMA_VERSION=8
uint16 schema_version
string node              # the node that sent them: the routers' process, which reads /dgn/tick for them (v6)
TickReport[] reports
