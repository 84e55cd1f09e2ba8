"""Real photographs shipped with geoprior, for ``geoprior demo --real``: a hand-held capture under room light.

``lino_basket/``: eight 320² images of the LINO-UniPS repository's basket capture. Its MIT licence
(``LICENSE.lino_basket``) and where it comes from and what was changed (``README.md``) sit beside the folder, so
that the folder holds the images alone. A data folder: nothing here imports the rest of geoprior.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

__all__ = ["BASKET_ATTRIBUTION", "basket_folder"]

#: The line every output made from the basket carries.
BASKET_ATTRIBUTION = ("basket: 8 photographs from the LINO-UniPS repository (github.com/houyuanchen111/LINO_UniPS, "
                      "data/Real_data/basket), MIT licence, reduced to 320 x 320")


def basket_folder() -> Path:
    """The folder of the shipped basket capture: ``L_1.png`` ... ``L_8.png``, nothing else."""
    return Path(str(files(__name__) / "lino_basket"))
