"""A Meshroom node that runs ``geoprior predict --sfm`` on the poses of an SfMData file.

A Meshroom plugin folder, not part of the Python package: point Meshroom at the folder above this one
(``MESHROOM_PLUGINS_PATH``; the README says how to find it). Each pose of the input SfMData (its views
under different lights) becomes one normal map, written with the file names of AliceVision's PhotometricStereo
node (``writer`` alicevision) or of the meshroomHub nodes (``writer`` meshroom-plugin), so the node's outputs plug
into the same downstream nodes. ``config.json`` beside it sets ``GEOPRIOR_CHECKPOINT`` (default: the official
GeoUniPS weights by name; a path to a ``.pytmodel`` / ``.safetensors`` file works too).
"""

__version__ = "1.0"

from meshroom.core import desc


class GeoPriorPS(desc.CommandLineNode):
    commandLine = ("geoprior predict --sfm {inputPathValue} --output {outputPathValue} --layout {writerValue} "
                   "--checkpoint {checkpointValue} --shading {shadingValue} --max-res {maxResValue} "
                   "--device {deviceValue}")
    category = "Photometric Stereo"
    documentation = """
Universal photometric stereo with a geometry prior (GeoUniPS, rebuilt by geoprior): one normal map per pose of
the input SfMData, from the views of that pose, with no light calibration.
"""

    inputs = [
        desc.File(name="inputPath", label="SfMData", description="Input SfMData file (views grouped by pose).",
                  value=""),
        desc.ChoiceParam(name="writer", label="Output Files",
                         description="Whose file names and encodings to write: AliceVision's PhotometricStereo node "
                                     "(OpenCV camera frame) or the meshroomHub nodes (OpenGL camera frame).",
                         value="alicevision", values=["alicevision", "meshroom-plugin"], exclusive=True),
        desc.StringParam(name="checkpoint", label="Weights",
                         description="GeoUniPS weights: 'geounips' (the official ones), a Hub repo or a file.",
                         value="${GEOPRIOR_CHECKPOINT}"),
        desc.ChoiceParam(name="shading", label="Shading Stage",
                         description="auto: keep the uncalibrated shading stage where the images support it; on: "
                                     "always; detail: its fine detail on the network's frame; off: never.",
                         value="auto", values=["auto", "on", "detail", "off"], exclusive=True),
        desc.IntParam(name="maxRes", label="Max Resolution", description="Longest side the network sees.",
                      value=1024, range=(64, 8192, 64)),
        desc.StringParam(name="device", label="Device", description="cuda, cuda:N, cpu or mps.", value="cuda"),
    ]

    outputs = [
        desc.File(name="outputPath", label="Output Folder", description="Output folder.",
                  value="{nodeCacheFolder}"),
        desc.File(name="outputSfmDataNormal", label="SfMData Normal",
                  description="SfMData listing the world-frame normal maps, one view per pose.",
                  value="{nodeCacheFolder}/normalMaps.sfm", group=""),
        desc.File(name="outputSfmDataAlbedo", label="SfMData Albedo",
                  description="SfMData listing the albedo maps (where the shading stage gave one).",
                  value="{nodeCacheFolder}/albedoMaps.sfm", group=""),
        desc.File(name="normals", label="Normal Maps Camera", description="Normal maps in the camera frame.",
                  semantic="image", value="{nodeCacheFolder}/<POSE_ID>_normals.exr", group=""),
        desc.File(name="normalsPNG", label="Normal Maps Camera (PNG)", description="The same as PNG.",
                  semantic="image", value="{nodeCacheFolder}/<POSE_ID>_normals.png", group=""),
        desc.File(name="normalsWorld", label="Normal Maps World", description="Normal maps in the world frame.",
                  semantic="image", value="{nodeCacheFolder}/<POSE_ID>_normals_w.exr", group=""),
        desc.File(name="albedo", label="Albedo Maps", description="Albedo maps.",
                  semantic="image", value="{nodeCacheFolder}/<POSE_ID>_albedo.png", group=""),
    ]
