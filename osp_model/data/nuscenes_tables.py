"""The nuScenes v1.0 tables, read straight from their JSON files (no devkit), indexed by token.

Used by `osp nuscenes-infos` (osp_model.data.nuscenes_infos) and `osp nuscenes-to-bag`
(osp_ros.tools.nuscenes_to_bag).
"""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["TABLES", "NuScenesError", "NuScenesTables"]

TABLES = ("scene", "sample", "sample_data", "calibrated_sensor", "sensor", "ego_pose", "log")


class NuScenesError(RuntimeError):
    """A data set or scene that cannot be converted; the message says why."""


class NuScenesTables:
    """The nuScenes tables a conversion needs, indexed by token (no devkit)."""

    def __init__(self, dataroot: Path | str, version: str = "v1.0-mini") -> None:
        self.dataroot = Path(dataroot)
        folder = self.dataroot / version
        if not folder.is_dir():
            raise NuScenesError(f"no table folder {folder} (expected <dataroot>/<version>/*.json)")
        self.tables: dict[str, dict[str, dict]] = {}
        for name in TABLES:
            path = folder / f"{name}.json"
            if not path.is_file():
                if name in ("ego_pose", "log"):  # a bag can do without them (no /tf, /odom then)
                    self.tables[name] = {}
                    continue
                raise NuScenesError(f"missing table {path}")
            try:
                rows = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError) as exc:
                raise NuScenesError(f"cannot read {path}: {exc}") from None
            self.tables[name] = {r["token"]: r for r in rows}

    def get(self, table: str, token: str) -> dict:
        try:
            return self.tables[table][token]
        except KeyError:
            raise NuScenesError(f"{table} has no token {token!r}") from None

    def scene(self, name: str) -> dict:
        for row in self.tables["scene"].values():
            if row["name"] == name:
                return row
        names = sorted(r["name"] for r in self.tables["scene"].values())
        raise NuScenesError(f"no scene {name!r}; the data set has {', '.join(names) or 'none'}")

    def samples(self, scene: dict) -> list[dict]:
        """The scene's samples in time order (the first_sample_token -> next chain)."""
        out, token, seen = [], scene["first_sample_token"], set()
        while token:
            if token in seen:
                raise NuScenesError(f"sample chain of {scene['name']} loops at {token}")
            seen.add(token)
            s = self.get("sample", token)
            out.append(s)
            token = s.get("next", "")
        return out

    def channel(self, sample_data: dict) -> tuple[str, str, dict]:
        """(channel, modality, calibrated_sensor row) of a sample_data row."""
        cs = self.get("calibrated_sensor", sample_data["calibrated_sensor_token"])
        sensor = self.get("sensor", cs["sensor_token"])
        return sensor["channel"], sensor["modality"], cs
