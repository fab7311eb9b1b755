"""Track id → RGB colour (0-255), shared by the sinks so a person has one colour in every viewer."""

from __future__ import annotations

# Tableau's categorical colours less its grey (kept for people without a track): distinct on dark
# and light backgrounds.
_PALETTE: tuple[tuple[int, int, int], ...] = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (188, 189, 34),
    (23, 190, 207),
)
UNTRACKED_RGB: tuple[int, int, int] = (160, 160, 160)


def track_color(track_id: int | None) -> tuple[int, int, int]:
    """The RGB colour (0-255 each) of a track id; ids cycle through a 9-colour palette, None is grey."""
    if track_id is None:
        return UNTRACKED_RGB
    return _PALETTE[(track_id - 1) % len(_PALETTE)]
