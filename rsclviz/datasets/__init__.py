"""LeRobot-format datasets: the v3.0 writer, v3.0/v2.1 readers and GR00T modality.json.

- `write_dataset(root, episodes, fps=...)`: stream `Episode`s into a LeRobot v3.0 dataset.
- `open_dataset(path) -> Dataset`: read LeRobot v3.0 / v2.0 / v2.1 (parquet images or mp4).
"""

from rsclviz.datasets.episode import IMAGE_PREFIX, Episode
from rsclviz.datasets.lerobot_v3 import write_dataset
from rsclviz.datasets.reader import Dataset, open_dataset

__all__ = ["IMAGE_PREFIX", "Dataset", "Episode", "open_dataset", "write_dataset"]
