"""Datasets: the native format, generators and importers, and the training sampler."""

from cape.data.format import Dataset, DatasetMeta, Episode, open_dataset, write_dataset
from cape.data.split import Split, action_stats, split_episodes

__all__ = ["Dataset", "DatasetMeta", "Episode", "Split", "action_stats", "open_dataset", "split_episodes",
           "write_dataset"]
