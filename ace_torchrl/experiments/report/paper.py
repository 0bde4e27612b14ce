"""The paper's Tables 3-6, transcribed, for the reports to show beside ours."""

from __future__ import annotations

from typing import Any

__all__ = ["PAPER"]


def _row(R: float, sigma: float, k: int, rgr: float, egr: float) -> dict[str, Any]:
    return {"R": R, "sigma": sigma, "trapped": sigma <= -0.2, "k": k, "rgr": rgr, "egr": egr}


#: The paper's Tables 3-6 per preset and change (1-based): R, sigma, trapped, k, reward and
#: efficiency growth rates (%) against MA-D. Table 6's "Original" rows (before any change)
#: have no counterpart in our per-change tables and are left out. As printed, including the
#: two entries inconsistent with the paper's own R column: Table 3's ES reward growth rate
#: (8.5%; (26.46 - 23.64) / 23.64 is 11.9%) and Table 6's ACE-D sigma (-0.032;
#: (30.37 - 31.28) / 31.28 is -0.029).
PAPER: dict[str, dict[int, dict[str, dict[str, Any]]]] = {
    "ablation": {  # Table 3
        1: {
            "ma-s": _row(31.28, 0.0, 13, 32.32, -85.71),
            "ma-d": _row(23.64, -0.244, 7, 0.0, 0.0),
            "es": _row(26.46, -0.154, 9, 8.5, -28.6),
            "aw": _row(29.48, -0.058, 16, 24.7, -128.6),
            "ace-d": _row(29.56, -0.055, 6, 25.0, 14.3),
        }
    },
    "obstacles": {  # Table 4, scenario 1
        1: {
            "ma-s": _row(31.28, 0.0, 13, 34.89, -225.0),
            "ma-d": _row(23.19, -0.259, 4, 0.0, 0.0),
            "ace-d": _row(30.77, -0.016, 8, 32.69, -100.0),
        }
    },
    "agents_bunker": {  # Table 4, scenario 2
        1: {
            "ma-s": _row(33.9, 0.0, 21, 122.6, -320.0),
            "ma-d": _row(15.23, -0.551, 5, 0.0, 0.0),
            "ace-d": _row(35.98, 0.061, 11, 136.2, -120.0),
        }
    },
    "compound": {  # Table 4, scenario 3
        1: {
            "ma-s": _row(43.22, 0.0, 22, 44.69, -175.0),
            "ma-d": _row(29.87, -0.309, 8, 0.0, 0.0),
            "ace-d": _row(41.93, -0.03, 9, 40.37, -12.5),
        }
    },
    "continuous_1": {  # Table 5
        1: {
            "ma-s": _row(32.08, 0.0, 18, 32.51, -157.1),
            "ma-d": _row(24.21, -0.245, 7, 0.0, 0.0),
            "ace-d": _row(35.01, 0.091, 9, 44.61, -28.57),
        },
        2: {
            "ma-s": _row(31.28, 0.0, 13, 31.48, -160.0),
            "ma-d": _row(23.79, -0.239, 5, 0.0, 0.0),
            "ace-d": _row(33.54, 0.072, 10, 40.98, -100.0),
        },
    },
    "continuous_2": {  # Table 6
        2: {
            "ma-s": _row(31.28, 0.0, 13, 34.71, -160.0),
            "ma-d": _row(23.22, -0.258, 5, 0.0, 0.0),
            "ace-d": _row(30.37, -0.032, 9, 30.79, -80.0),
        }
    },
}
