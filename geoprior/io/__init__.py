"""Reading photometric-stereo data and writing normal maps (numpy in, numpy out; no torch)."""

from geoprior.io.datasets import (
    PSObject,
    detect_format,
    read_diligent,
    read_image_folder,
    read_luces,
    read_object,
    read_ps_folder,
)
from geoprior.io.images import (
    IMAGE_EXTENSIONS,
    ImageData,
    decode_normal_map,
    encode_normal_map,
    read_image,
    read_image_native,
    read_mask,
    read_normal_map,
    write_error_map,
    write_normal_exr,
    write_normal_npy,
    write_normal_png,
    write_tiled_preview,
)

__all__ = [
    "IMAGE_EXTENSIONS",
    "ImageData",
    "PSObject",
    "decode_normal_map",
    "detect_format",
    "encode_normal_map",
    "read_diligent",
    "read_image",
    "read_image_folder",
    "read_image_native",
    "read_luces",
    "read_mask",
    "read_normal_map",
    "read_object",
    "read_ps_folder",
    "write_error_map",
    "write_normal_exr",
    "write_normal_npy",
    "write_normal_png",
    "write_tiled_preview",
]
