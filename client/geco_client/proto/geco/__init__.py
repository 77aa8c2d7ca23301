"""Generated code of protos/geco (``make proto``)."""
