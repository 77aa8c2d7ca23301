"""Meta-World simulation: expert demonstrations, closed-loop evaluation, the OOD experiment, plots.

Needs the optional extra ``pip install -e '.[metaworld]'`` (``metaworld==3.1.1``, which pins
``mujoco==3.3.0``, and ``matplotlib``). Importing this package is free; the simulator is imported
by the modules that step it (``envs``, ``collect``, ``evaluate``, ``ood``).
"""
