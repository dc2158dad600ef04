"""Generated protobuf/gRPC code of protos/egoavatar/v1 (by `make protos`, run by `make setup`)."""
