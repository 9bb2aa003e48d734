"""Open stereo reconstruction: a frame's point cloud from its rectified stereo pair (OpenCV SGBM).

The thesis took its clouds from Agisoft PhotoScan; here ``cv2.stereoRectify`` +
``cv2.initUndistortRectifyMap`` rectify the rig once per shot, and each frame is matched with
``cv2.StereoSGBM`` and triangulated with ``cv2.reprojectImageTo3D`` into world coordinates.
"""

from stickwarp.stereo.config import StereoConfig
from stickwarp.stereo.reconstruct import (
    Rectification,
    StereoCloud,
    StereoError,
    disparity_to_points,
    make_matcher,
    match_disparity,
    reconstruct_pair,
    rectify_images,
    rectify_rig,
)
from stickwarp.stereo.stage import StereoStage

__all__ = ["StereoConfig", "StereoStage", "StereoError", "Rectification", "StereoCloud", "rectify_rig",
           "rectify_images", "make_matcher", "match_disparity", "disparity_to_points", "reconstruct_pair"]
