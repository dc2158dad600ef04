"""The BVH reader and writer live in ``egoavatar.bvh`` (I/O layer); the names that ``studio.mocap`` and the
gateway still import from here are re-exported."""

from egoavatar.bvh import Bvh, bvh_rest_positions, parse_bvh, read_bvh, write_bvh  # noqa: F401
