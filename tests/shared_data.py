"""Where the tests find real data: ../shared beside the repository (environment variables win)."""
import os
from pathlib import Path

import pytest

from landmarks.proposals import BING_MODEL_FILES

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("LANDMARKS_SHARED", REPO.parent / "shared"))
BING_DIR = Path(os.environ.get("LANDMARKS_BING_DIR") or SHARED / "models" / "bing")
HAVE_BING = all((BING_DIR / name).is_file() for name in BING_MODEL_FILES)
needs_bing = pytest.mark.skipif(not HAVE_BING, reason=f"BING model files not found in {BING_DIR} "
                                "(set LANDMARKS_BING_DIR to the folder holding ObjNessB2W8*.yml.gz)")
GP_MINI = Path(os.environ.get("LANDMARKS_GP_MINI") or SHARED / "data" / "gardens_point_mini")
TRAIN_IMAGES = SHARED / "data" / "train_images"
