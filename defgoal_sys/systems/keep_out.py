"""A cylindrical keep-out region for the tool tips (a virtual fixture), fitted to a cloud.

In the wrapping task the layer is wrapped around a rigid tube. A servo step that would put
a grasped edge inside the tube crushes the layer against it; the keep-out moves such a
commanded tool-tip position radially out to the tube's fitted radius plus a clearance.

With an axial band (:meth:`CylinderKeepOut.WithAxialBand`) each arm's commanded tool tip
also stays within a band along the axis around where it grasped: a wrap moves the edges
round the tube, in the plane across it, and the learned servo's drift of the two edges
along the axis in opposite directions shears the layer off the tube's ends. With a floor
(:meth:`CylinderKeepOut.WithFloor`) each arm's commanded tool tip also stays at or above
its grasp height less a margin, as the servo's training paths do: a tool driven below it
drags the grasped edge into the compliant base. Over the top
(:meth:`CylinderKeepOut.WithOverTheTop`), a commanded position inside the region and below
the axis goes to the mirror point above it rather than radially down: the tube lies on the
layer, so a tool at the tube's side that slides down its surface ends up pushing its edge
into the gap beneath the tube, where the layer is held between tube and base.

The tube is estimated from the perceived context cloud (its partial view), not from the
simulator's ground truth: the axis is the cloud's principal direction, and the circle in
the plane across it is an algebraic least-squares fit (Kasa) of the projected points,
which also fits a partial arc; then all five parameters (axis direction, axis position,
radius) are refined together by least squares of the points' distances to the surface
(``scipy.optimize.least_squares``), which removes the bias of a principal direction tilted
by the partial view.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# Fewest points a fit accepts.
MIN_FIT_POINTS = 10


@dataclasses.dataclass(frozen=True)
class CylinderKeepOut:
    """An infinite cylinder that commanded tool-tip positions are kept out of.

    Attributes:
        p_WA: ``(3,)`` a point on the axis, world frame, metres.
        axis_W: ``(3,)`` unit axis direction, world frame.
        radius_m: Radius of the region (the fitted tube radius plus the clearance), m.
        band_centres_m: ``(A,)`` per arm, the centre of its axial band: the position
            along the axis (from ``p_WA``) of its grasp, metres; empty: no band.
        band_half_width_m: Half the width of every arm's axial band, metres.
        floor_heights_m: ``(A,)`` per arm, the lowest world height ``z`` its commanded
            tool tip may take, metres; empty: no floor.
        over_the_top: Whether a position inside the region and below the axis is moved
            to the surface at its mirror image above the axis (the horizontal plane
            through the axis) instead of radially.
    """

    p_WA: np.ndarray
    axis_W: np.ndarray
    radius_m: float
    band_centres_m: tuple[float, ...] = ()
    band_half_width_m: float = 0.0
    floor_heights_m: tuple[float, ...] = ()
    over_the_top: bool = False

    @classmethod
    def FromCloud(cls, cloud_W: np.ndarray, *, clearance_m: float) -> CylinderKeepOut:
        """Fits the tube to a cloud of its surface and adds ``clearance_m`` to its radius.

        Args:
            cloud_W: ``(K, 3)`` points on the tube's visible surface, world frame, metres,
                ``K >= MIN_FIT_POINTS``, spread along the axis more than across it.
            clearance_m: Extra radius, metres, ``>= 0``.

        Returns:
            The keep-out region.

        Raises:
            ValueError: On a cloud of the wrong shape, with non-finite values or too few
                points, a negative clearance, or a degenerate fit.
        """
        cloud = np.asarray(cloud_W, float)
        if cloud.ndim != 2 or cloud.shape[1] != 3:
            raise ValueError(f"CylinderKeepOut: expected a (K, 3) cloud, got shape {cloud.shape}")
        if len(cloud) < MIN_FIT_POINTS:
            raise ValueError(f"CylinderKeepOut: expected >= {MIN_FIT_POINTS} points, got {len(cloud)}")
        if not np.all(np.isfinite(cloud)):
            raise ValueError("CylinderKeepOut: expected finite points, got NaN or inf")
        if not np.isfinite(clearance_m) or clearance_m < 0:
            raise ValueError(f"CylinderKeepOut: clearance_m: expected >= 0, got {clearance_m}")
        centre = cloud.mean(axis=0)
        _, _, directions = np.linalg.svd(cloud - centre, full_matrices=False)
        axis, across_u, across_v = directions
        u, v = (cloud - centre) @ across_u, (cloud - centre) @ across_v
        design = np.column_stack([2.0 * u, 2.0 * v, np.ones_like(u)])
        (a, b, c), *_ = np.linalg.lstsq(design, u * u + v * v, rcond=None)
        radius_sq = c + a * a + b * b
        if not radius_sq > 0:
            raise ValueError(f"CylinderKeepOut: the circle fit is degenerate (radius^2 = {radius_sq})")
        p_WA, axis, radius = _refine(cloud, centre + a * across_u + b * across_v, axis, float(np.sqrt(radius_sq)))
        return cls(p_WA=p_WA, axis_W=axis, radius_m=radius + float(clearance_m))

    def WithAxialBand(self, grasp_points_W: np.ndarray, *, half_width_m: float) -> CylinderKeepOut:
        """This region plus, for each arm, an axial band of ``+-half_width_m`` round its grasp.

        Args:
            grasp_points_W: ``(A, 3)`` the arms' grasp points, world frame, metres.
            half_width_m: Half the band's width, metres, ``>= 0``.

        Returns:
            The region with the bands (``project(p_W, arm)`` keeps ``arm`` in its band).

        Raises:
            ValueError: On grasp points of the wrong shape or non-finite, or a negative width.
        """
        grasps = _checked_grasps(grasp_points_W, half_width_m=half_width_m)
        centres = tuple(float(c) for c in (grasps - self.p_WA) @ self.axis_W)
        return dataclasses.replace(self, band_centres_m=centres, band_half_width_m=float(half_width_m))

    def WithFloor(self, grasp_points_W: np.ndarray, *, below_grasp_m: float) -> CylinderKeepOut:
        """This region plus, for each arm, a floor ``below_grasp_m`` under its grasp height.

        Args:
            grasp_points_W: ``(A, 3)`` the arms' grasp points, world frame, metres.
            below_grasp_m: How far below its grasp an arm's tool tip may go, metres, ``>= 0``.

        Returns:
            The region with the floors (``project(p_W, arm)`` keeps ``arm`` above its floor).

        Raises:
            ValueError: On grasp points of the wrong shape or non-finite, or a negative margin.
        """
        grasps = _checked_grasps(grasp_points_W, below_grasp_m=below_grasp_m)
        floors = tuple(float(z) - float(below_grasp_m) for z in grasps[:, 2])
        return dataclasses.replace(self, floor_heights_m=floors)

    def WithOverTheTop(self) -> CylinderKeepOut:
        """This region, with positions inside it and below its axis moved up round it (to
        the surface at their mirror image across the horizontal plane through the axis),
        never down towards the gap under the tube."""
        return dataclasses.replace(self, over_the_top=True)

    def distance_to_axis(self, p_W: np.ndarray) -> float:
        """Distance of a point from the axis, metres."""
        offset = np.asarray(p_W, float) - self.p_WA
        return float(np.linalg.norm(offset - (offset @ self.axis_W) * self.axis_W))

    def project(self, p_W: np.ndarray, arm: int = 0) -> np.ndarray:
        """The point itself if it lies outside the region (in ``arm``'s axial band and above its
        floor), else moved radially onto the region's surface (along the axis into the band,
        and up onto the floor; a point the radial move would take below the floor goes to
        the region's surface at the floor's height instead). With :attr:`over_the_top` a
        point inside the region and below the axis goes to the surface at its mirror image
        above the axis.

        Args:
            p_W: ``(3,)`` a commanded position, world frame, metres.
            arm: Index of the commanding arm (its band; unused without bands).

        Returns:
            ``(3,)`` float64 position at least ``radius_m`` from the axis (a point exactly
            on the axis moves straight up, +z).

        Raises:
            IndexError: If there are bands or floors and ``arm`` has none.
        """
        p_W = np.array(p_W, float)
        floor = self.floor_heights_m[arm] if self.floor_heights_m else None
        if floor is not None and p_W[2] < floor:
            p_W[2] = floor
        offset = p_W - self.p_WA
        if self.band_centres_m:
            position = float(offset @ self.axis_W)
            centre = self.band_centres_m[arm]
            kept = min(max(position, centre - self.band_half_width_m), centre + self.band_half_width_m)
            if kept != position:
                p_W = p_W + (kept - position) * self.axis_W
                offset = p_W - self.p_WA
        along = (offset @ self.axis_W) * self.axis_W
        radial = offset - along
        distance = float(np.linalg.norm(radial))
        projected = p_W
        if distance < self.radius_m:
            if distance < 1e-9:
                radial = self._up_across_axis()
                distance = float(np.linalg.norm(radial))
            if self.over_the_top:
                up = self._unit_up_across_axis()
                height = float(radial @ up)
                if height < 0.0:  # Below the axis: mirror it above (same distance from the axis).
                    radial = radial - 2.0 * height * up
            projected = self.p_WA + along + radial * (self.radius_m / distance)
            if floor is not None and projected[2] < floor - 1e-12:
                projected = self._on_surface_at_height(p_W, floor)
        return projected

    def _up_across_axis(self) -> np.ndarray:
        """World +z with its component along the axis removed (not normalised)."""
        z = np.array([0.0, 0.0, 1.0])
        return z - (z @ self.axis_W) * self.axis_W

    def _unit_up_across_axis(self) -> np.ndarray:
        """:meth:`_up_across_axis`, normalised."""
        up = self._up_across_axis()
        return up / np.linalg.norm(up)

    def _on_surface_at_height(self, p_W: np.ndarray, height_m: float) -> np.ndarray:
        """The point of the region's surface at world height ``height_m`` in ``p_W``'s
        cross-section, on ``p_W``'s side of the axis (``p_W`` itself where the height lies
        outside the region's vertical extent)."""
        offset = p_W - self.p_WA
        along = (offset @ self.axis_W) * self.axis_W
        up = self._unit_up_across_axis()
        side = np.cross(self.axis_W, up)
        vertical = (height_m - self.p_WA[2] - along[2]) / up[2]
        across = float((offset - along) @ side)
        if vertical * vertical < self.radius_m ** 2:
            reach = float(np.sqrt(self.radius_m ** 2 - vertical * vertical))
            across = max(abs(across), reach) * (1.0 if across >= 0 else -1.0)
        return self.p_WA + along + across * side + vertical * up


def _checked_grasps(grasp_points_W: np.ndarray, **lengths_m: float) -> np.ndarray:
    """``(A, 3)`` float64 grasp points, A >= 1, finite, after checking that each named
    length is finite and ``>= 0``; else ValueError naming the problem."""
    grasps = np.asarray(grasp_points_W, float)
    if grasps.ndim != 2 or grasps.shape[1] != 3 or len(grasps) == 0:
        raise ValueError(f"CylinderKeepOut: expected (A, 3) grasp points, got shape {grasps.shape}")
    if not np.all(np.isfinite(grasps)):
        raise ValueError("CylinderKeepOut: expected finite grasp points, got NaN or inf")
    for name, value in lengths_m.items():
        if not (np.isfinite(value) and value >= 0):
            raise ValueError(f"CylinderKeepOut: {name}: expected >= 0, got {value}")
    return grasps


def _refine(cloud: np.ndarray, p_WA: np.ndarray, axis: np.ndarray, radius: float
            ) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares cylinder fit from an initial guess: ``(p_WA, unit axis, radius)``."""
    from scipy.optimize import least_squares

    axis = axis / np.linalg.norm(axis)
    # Parameters: axis tilt (two small angles about the initial axis's normals), the axis
    # point's shift in the initial normal plane (two lengths) and the radius.
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    normal_u = np.cross(axis, helper)
    normal_u /= np.linalg.norm(normal_u)
    normal_v = np.cross(axis, normal_u)

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        direction = axis + x[0] * normal_u + x[1] * normal_v
        return p_WA + x[2] * normal_u + x[3] * normal_v, direction / np.linalg.norm(direction), x[4]

    def residuals(x: np.ndarray) -> np.ndarray:
        point, direction, r = unpack(x)
        offset = cloud - point
        radial = offset - np.outer(offset @ direction, direction)
        return np.linalg.norm(radial, axis=1) - r

    # Robust loss: points of the flat end caps (seen from the camera) are outliers here.
    solution = least_squares(residuals, np.array([0.0, 0.0, 0.0, 0.0, radius]), x_scale="jac",
                             loss="soft_l1", f_scale=5e-4)
    point, direction, r = unpack(solution.x)
    if not (np.isfinite(r) and r > 0):
        raise ValueError(f"CylinderKeepOut: the cylinder fit is degenerate (radius {r})")
    return point, direction, float(r)
