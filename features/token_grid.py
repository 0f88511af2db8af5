"""Where an image token sits: the grid that patch tokens are pooled to, and each token's camera, row
and column.

The panorama is FRONT_LEFT | FRONT | FRONT_RIGHT side by side, each camera a third of its columns
(features/panorama.py), so a grid whose column count is a multiple of the three cameras gives every
camera its own columns: a token never mixes two cameras. The grid is written COLUMNSxROWS over the
whole panorama ("6x2": each camera 2 columns by 2 rows); tokens are in row-major order. The side
panorama (SIDE_LEFT | SIDE_RIGHT, `preprocess --side-cameras`) is pooled to the grid of as many
cells per camera (`TokenGrid.on_cameras`: 6x2 -> 4x2), each token's camera 0 or 1 of its two.

Without torch, so that parsing options stays quick; features.encoders pools the tokens.
"""

from __future__ import annotations

import dataclasses

from common.errors import UsageError
from wod_e2e.schema import PANORAMA_CAMERAS, SIDE_PANORAMA_CAMERAS

CAMERAS = len(PANORAMA_CAMERAS)  # the panorama's cameras, left to right
SIDE_CAMERAS = len(SIDE_PANORAMA_CAMERAS)  # the side panorama's
# Chosen by `python -m bench.vision_probe --grids` (README, "Image tokens"): the best ridge gain
# per byte among the camera-aligned grids.
DEFAULT_TOKEN_GRID = "6x2"
NO_TOKENS = "none"


@dataclasses.dataclass(frozen=True)
class TokenGrid:
    columns: int  # over the whole panorama
    rows: int
    cameras: int = CAMERAS  # side by side in the panorama, each `columns // cameras` of the columns

    @classmethod
    def parse(cls, spec: str) -> TokenGrid:
        """'COLUMNSxROWS' -> TokenGrid; refuses a grid that splits a camera's columns."""
        parts = str(spec).lower().split("x")
        if len(parts) != 2 or not all(part.isdigit() and int(part) > 0 for part in parts):
            raise UsageError(f"a token grid is COLUMNSxROWS, e.g. {DEFAULT_TOKEN_GRID}; got {spec!r}")
        grid = cls(int(parts[0]), int(parts[1]))
        if grid.columns % CAMERAS:
            raise UsageError(f"token grid {spec}: its {grid.columns} columns must be a multiple of the "
                             f"{CAMERAS} cameras, so that no token mixes two cameras")
        return grid

    @property
    def spec(self) -> str:
        return f"{self.columns}x{self.rows}"

    @property
    def tokens(self) -> int:
        return self.columns * self.rows

    def on_cameras(self, cameras: int) -> TokenGrid:
        """The grid with as many columns and rows per camera over a panorama of `cameras` cameras."""
        return TokenGrid(self.columns // self.cameras * cameras, self.rows, cameras)

    def layout(self) -> dict[str, list[int]]:
        """{"camera", "row", "column"}: each a list of `tokens` ints, row-major."""
        return cell_layout(self.columns, self.rows, self.cameras)


def cell_layout(columns: int, rows: int, cameras: int = CAMERAS) -> dict[str, list[int]]:
    """Camera, row and column of each cell of a columns x rows grid over a panorama of `cameras`
    cameras, row-major; a cell's camera is the one its centre falls in (for a grid not aligned with
    the cameras)."""
    cells = [(row, column) for row in range(rows) for column in range(columns)]
    return {"camera": [int((column + 0.5) * cameras / columns) for _, column in cells],
            "row": [row for row, _ in cells], "column": [column for _, column in cells]}
