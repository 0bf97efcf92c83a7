"""The paper's model: VMamba dual pyramid, xNetVLAD heads, multi-view range descriptors."""

from .config import ModelConfig
from .net import XModalNet, build_model, view_roll_change
from .scan import cuda_scan_available, selective_scan

__all__ = ["ModelConfig", "XModalNet", "build_model", "view_roll_change", "selective_scan", "cuda_scan_available"]
