"""Prediction: :class:`Predictor` takes images in memory to full-frame normals and owns pre- and post-processing.

The preprocessing it runs (crop, resize, normalise, subset) is :mod:`geoprior.data.transforms`, re-exported here
under the names this module has always had.
"""
from geoprior.data.transforms import PreparedImages, prepare_images, select_images, uncrop_prediction, working_size
from geoprior.predict.predictor import Prediction, Predictor

__all__ = ["Prediction", "Predictor", "PreparedImages", "prepare_images", "select_images", "uncrop_prediction",
           "working_size"]
