"""The robot side in simulation: Meta-World tasks in MuJoCo, driven through a remote policy.

Needs the ``sim`` extra (``pip install 'geco-client[sim]'``: ``metaworld==3.1.1``, which pins
``mujoco``, and Pillow for ``--render``). Importing this package is free; the simulator is
imported when an env is built.
"""
