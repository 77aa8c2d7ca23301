"""``geco.v1.PolicyService`` and the gRPC server: interceptors, streams, status mapping."""
