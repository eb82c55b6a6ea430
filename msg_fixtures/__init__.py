"""Test and demo bags of the synthetic world (see README.md); `make_fixtures` regenerates them."""

from pathlib import Path

FIXTURE_DIR = Path(__file__).resolve().parent
DRIVE_SMALL = FIXTURE_DIR / "drive_small"
DRIVE_SMALL_CALIBRATION = FIXTURE_DIR / "drive_small.calibration.yaml"
# The same drive through config/calibration_robot4.yaml's four cameras (README.md).
ROBOT4_SMALL = FIXTURE_DIR / "robot4_small"
ROBOT4_SMALL_CALIBRATION = FIXTURE_DIR / "robot4_small.calibration.yaml"

__all__ = ["DRIVE_SMALL", "DRIVE_SMALL_CALIBRATION", "FIXTURE_DIR", "ROBOT4_SMALL", "ROBOT4_SMALL_CALIBRATION"]
