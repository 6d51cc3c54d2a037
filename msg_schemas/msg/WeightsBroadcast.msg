# A policy's weights (reliable, transient-local: a late policy node gets the latest).
# Never pickle: the payload is a safetensors file, checked against sha256 before use.
uint16 SCHEMA_VERSION=4
uint16 schema_version
uint32 version
string name
string sha256
string sidecar_json      # the checkpoint sidecar: model config, observation spec, training
uint8[] safetensors
