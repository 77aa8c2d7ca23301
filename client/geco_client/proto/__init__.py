"""Generated protobuf and gRPC code of ``protos/`` (needs the ``grpc`` extra: grpcio, protobuf).

- ``geco_client.proto.geco.v1.policy_pb2`` / ``policy_pb2_grpc``: ``geco.v1.PolicyService``.
- ``geco_client.proto.inference.grpc_inference_pb2`` / ``_pb2_grpc``: the Open Inference
  Protocol's ``inference.GRPCInferenceService``. It declares the same ``inference.*`` symbols as
  ``tritonclient.grpc``, so the two cannot be imported into one process.

Do not edit the ``*_pb2*`` files: ``make proto`` regenerates them.
"""
