"""The Foxglove 3-D scene of a flight: the bodies, the cable and the desired point as ``foxglove.SceneUpdate``
entities, and the frames world -> vehicle, load, desired as ``foxglove.FrameTransforms`` (ENU, display frame
``world``)."""

from __future__ import annotations

from typing import Any

def stamp(ns: int) -> dict[str, int]:
    sec, nsec = divmod(ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _xyz(v: list[float]) -> dict[str, float]:
    return {"x": v[0], "y": v[1], "z": v[2]}


_IDENTITY_POSE = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
_FOREVER = {"sec": 0, "nsec": 0}


def _sphere(center: list[float], size: float, rgba: tuple[float, float, float, float]) -> dict[str, Any]:
    return {"pose": {"position": _xyz(center), "orientation": _IDENTITY_POSE["orientation"]},
            "size": {"x": size, "y": size, "z": size}, "color": dict(zip("rgba", rgba))}


def _line(points: list[list[float]], thickness: float, rgba: tuple[float, float, float, float]) -> dict[str, Any]:
    return {"type": 0, "pose": _IDENTITY_POSE, "thickness": thickness, "scale_invariant": False,
            "points": [_xyz(q) for q in points], "color": dict(zip("rgba", rgba)), "colors": [], "indices": []}


def _entity(stamp: dict[str, int], entity_id: str, **primitives: list[dict[str, Any]]) -> dict[str, Any]:
    entity: dict[str, Any] = {"timestamp": stamp, "frame_id": "world", "id": entity_id, "lifetime": _FOREVER,
                              "frame_locked": False, "metadata": []}
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        entity[kind] = primitives.get(kind, [])
    return entity


def frame_transforms(stamp: dict[str, int], z: list[float], p_star: list[float]) -> dict[str, Any]:
    """/tf: world -> vehicle, load and desired (translations only; the bodies are points)."""
    frames = (("vehicle", z[3:6]), ("load", z[0:3]), ("desired", p_star))
    return {"transforms": [
        {"timestamp": stamp, "parent_frame_id": "world", "child_frame_id": name, "translation": _xyz(where),
         "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}} for name, where in frames]}


def bodies(stamp: dict[str, int], z: list[float], p_star: list[float]) -> dict[str, Any]:
    """/scene: the load, the vehicle, the desired point and the cable between the bodies."""
    entity = _entity(stamp, "bodies",
                     spheres=[_sphere(z[0:3], 0.15, (0.95, 0.55, 0.1, 1.0)),
                              _sphere(z[3:6], 0.3, (0.2, 0.45, 0.9, 1.0)),
                              _sphere(p_star, 0.08, (0.1, 0.75, 0.3, 0.8))],
                     lines=[_line([z[3:6], z[0:3]], 0.02, (0.15, 0.15, 0.15, 1.0))])
    return {"deletions": [], "entities": [entity]}


def desired_path(stamp: dict[str, int], points: list[list[float]]) -> dict[str, Any]:
    """/scene: the desired load path as a line."""
    return {"deletions": [], "entities": [_entity(stamp, "desired_path",
                                                  lines=[_line(points, 0.015, (0.1, 0.75, 0.3, 0.6))])]}
