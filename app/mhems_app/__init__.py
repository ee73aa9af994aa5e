"""mhems_app: the application layer, the ``mhems`` command and the demo.

The top of the layers (``mhems`` library < ``mhems_offline`` DP < ``mhems_ros`` nodes <
``mhems_app``): it may import any of them, and nothing imports it (the layers contract in
``pyproject.toml``, checked by ``tests/test_layers.py``).
"""
