"""Generated code of protos/geco/v1/policy.proto (``make proto``)."""
