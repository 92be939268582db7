"""LeRobot-format datasets: the v3.0 writer, v3.0/v2.1 readers and GR00T modality.json."""
