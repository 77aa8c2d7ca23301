"""LeRobot's async-inference protocol (``transport.AsyncInference``) over the one data plane.

A stock LeRobot ``RobotClient`` (0.3.x and 0.4.x) drives a robot against GeCO Serve on the
opt-in ``--lerobot-port``. Payloads are pickles; they are decoded by an allow-list unpickler
(``unpickler.py``) onto inert types of our own (``messages.py``), never by ``pickle.loads``,
and replies are pickle streams written by hand (``replies.py``). Each robot has its own
session (``sessions.py``); every planning call goes through ``InferenceService.infer``.
"""
