"""The one tensor codec (limits, refusals) and the body decoders every transport uses."""
