"""Demonstration datasets beside the envs: the zarr layout and its checks (``dataset``), scripted-expert
collection (``collect``), pooling (``merge``), and the community formats (``export``: Minari and LeRobot;
``lerobot_format``: LeRobot's export and import). Importing it loads no simulator."""
