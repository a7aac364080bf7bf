"""The offline half: from a CSI store to verified ONNX model bundles.

``nets`` holds the networks, ``train`` the data preparation and training, ``bundle`` the export
and checkpoints, ``evaluate`` the measurements; ``pipeline`` joins them into ``hynn train``'s
bundles, ``adapt`` and ``parallel`` build on it, and ``cli``/``commands`` are the ``hynn``
subcommands (docs/getting-started.md).
"""
