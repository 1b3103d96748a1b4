"""trustloc's core: the types every package shares (`Camera`, `Pose`, the `MapDataset`
protocol, `DataError`) and its file I/O (atomic files, JSON, sharded HDF5 caches, line-numbered
text). It imports no other trustloc package."""
