"""Datasets read by the trainer and evaluator."""

from hgac.data.ycb_complete import SCHEMA_VERSION, YCBCompleteDataset, load_sample

__all__ = ["SCHEMA_VERSION", "YCBCompleteDataset", "load_sample"]
