"""Generated code of protos/inference/grpc_inference.proto (``make proto``)."""
