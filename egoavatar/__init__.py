"""egoavatar: egocentric fisheye video to a free-viewpoint full-body Gaussian avatar (EgoAvatar)."""

__version__ = "0.1.0"
