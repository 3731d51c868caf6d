"""Episode dataset store (tensorstore zarr v3), ALOHA HDF5 import, sampler, stats, prefetcher.

    store = EpisodeStore.create("data/my_task", DatasetMeta(fps=50, camera_names=("cam_high",),
                                                              image_size=(480, 640)))
    store.append(episode)                  # atomic per episode
    store = EpisodeStore.open("data/my_task"); ep = store[3]

data/README.md describes the on-disk format.
"""

from actjax.dataset.episode import JOINT_NAMES, DatasetError, DatasetMeta, Episode, validate_episode
from actjax.dataset.loader import Prefetcher
from actjax.dataset.sampler import Sampler, check_dataset_matches, split_episodes
from actjax.dataset.stats import compute_dataset_stats, dataset_stats, stats_for_config
from actjax.dataset.store import EpisodeStore

__all__ = [
    "JOINT_NAMES",
    "DatasetError",
    "DatasetMeta",
    "Episode",
    "EpisodeStore",
    "Prefetcher",
    "Sampler",
    "check_dataset_matches",
    "compute_dataset_stats",
    "dataset_stats",
    "split_episodes",
    "stats_for_config",
    "validate_episode",
]
