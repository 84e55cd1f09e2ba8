"""VGGT's depth as a baseline (supplementary 2.6): depth and camera heads, normals from the predicted depth."""
from .camera_head import CameraHead, pose_encoding_to_cameras, quaternion_to_matrix
from .model import VGGT_1B, VGGT_DEPTH_TINY, VGGTDepth, VGGTDepthConfig, VGGTDepthOutput

__all__ = ["CameraHead", "VGGTDepth", "VGGTDepthConfig", "VGGTDepthOutput", "VGGT_1B", "VGGT_DEPTH_TINY",
           "pose_encoding_to_cameras", "quaternion_to_matrix"]
