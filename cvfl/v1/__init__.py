"""Generated protobuf / gRPC code of the cvfl wire protocol v1 (see proto/; do not edit)."""
