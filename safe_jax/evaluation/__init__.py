"""The paper's protocol: splits, presets, metrics, early detection, typed results, the three axes,
replays."""
