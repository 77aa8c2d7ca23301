"""Generated code of protos/lerobot/services.proto, LeRobot's ``transport.AsyncInference`` (``make proto``)."""
