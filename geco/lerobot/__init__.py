"""LeRobot datasets in and out (needs the ``geco-serve[lerobot]`` extra: pyarrow, PyAV).

- ``dataset``: a LeRobot folder (v3.0, v2.1) as the arrays of a :class:`geco.data.EpisodeDataset`
  (``EpisodeDataset(path)`` calls it for a folder with ``meta/info.json``), with the mapping of
  :class:`geco_client.lerobot.KeyMapping`;
- ``writer``: :class:`LeRobotWriter`, episodes to a LeRobot v3.0 folder (``geco collect
  --format lerobot``) that LeRobot's own ``LeRobotDataset(repo_id, root=…)`` opens.

The reading itself is torch-free and lives in ``geco_client.lerobot`` (``geco-score`` streams
dataset folders with it).
"""
