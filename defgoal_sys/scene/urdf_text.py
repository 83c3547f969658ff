"""Text pieces shared by the URDF generators (PSM, Baxter, hand)."""

from __future__ import annotations

from collections.abc import Sequence


def format_number(value: float) -> str:
    """Float text with 15 significant digits; |x| < 1e-14 (rotation noise) becomes 0."""
    number = float(value)
    if abs(number) < 1e-14:
        return "0"
    return repr(float(f"{number:.15g}"))


def format_vector(values: Sequence[float]) -> str:
    """Space-separated :func:`format_number` of each value (URDF ``xyz``/``rpy``/``size``)."""
    return " ".join(format_number(value) for value in values)


def geometry_xml(kind: str, dims: Sequence[float]) -> str:
    """A URDF geometry element.

    Args:
        kind: ``"box"`` (dims = size x, y, z), ``"cylinder"`` or ``"capsule"`` (radius,
            length; capsules are Drake's URDF extension) or ``"sphere"`` (radius).
        dims: The sizes, metres.

    Returns:
        The element's text.

    Raises:
        ValueError: On another kind.
    """
    if kind == "box":
        return f'<box size="{format_vector(dims)}"/>'
    if kind in ("cylinder", "capsule"):
        return f'<{kind} radius="{format_number(dims[0])}" length="{format_number(dims[1])}"/>'
    if kind == "sphere":
        return f'<sphere radius="{format_number(dims[0])}"/>'
    raise ValueError(f"kind: expected box, cylinder, capsule or sphere, got {kind!r}")
