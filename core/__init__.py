"""trustloc's core: the types every package shares (`Camera`, `Pose`, the `MapDataset`
protocol, `DataError`) and its file I/O (atomic files, JSON, sharded HDF5 caches, line-numbered
text). It imports no other trustloc package."""

# OpenCV is loaded before pycolmap, which every core type imports: loaded first, pycolmap's
# bundled libraries left PIL's PNG encoder with a corrupted heap (SIGABRT "corrupted size vs.
# prev_size" in ImagingZipEncode while `trustloc benchmark` saved its figures). Loading
# OpenCV (or PIL, or scikit-learn) first avoids it; OpenCV is the lightest of them that every
# command needs anyway.
import cv2  # noqa: F401, E402
