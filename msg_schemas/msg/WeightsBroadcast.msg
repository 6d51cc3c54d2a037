# A policy's weights (reliable, transient-local: a late policy node gets the latest).
# Never pickle: the payload is a safetensors file, checked against sha256 before use.
uint16 SCHEMA_VERSION=8
uint16 schema_version
uint32 version
string name
string sha256
string sidecar_json      # the checkpoint sidecar: model config, observation spec, training
uint8[] safetensors
# Who sends it: the network it is for, the signing key's id and its Ed25519 signature over
# (network, name, version, sha256 of safetensors, sha256 of sidecar_json): dgn_routing.authority
string network
string signer
uint8[] signature
