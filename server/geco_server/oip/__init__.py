"""The Open Inference Protocol (KServe v2) over REST and gRPC: mapping, dispatch, metadata."""
