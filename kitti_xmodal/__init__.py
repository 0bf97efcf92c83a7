"""kitti-xmodal: camera-to-LiDAR place recognition on KITTI-format data."""

__version__ = "0.1.0"


def open_dataset(store, seq, **kwargs):
    """Sequence ``seq`` of a label store as a labelled xarray Dataset (needs the ``xarray``
    extra); see `kitti_xmodal.store.labelled.open_dataset`."""
    from .store.labelled import open_dataset as _open_dataset

    return _open_dataset(store, seq, **kwargs)
