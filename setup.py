"""Package discovery (the rest of the metadata is in pyproject.toml): every package under geoprior/, and adapters/
installed as geoprior_adapters, so a new subpackage needs no edit here."""
from setuptools import find_packages, setup

setup(packages=[*find_packages(include=["geoprior", "geoprior.*"]), "geoprior_adapters",
                *(f"geoprior_adapters.{name}" for name in find_packages("adapters"))])
