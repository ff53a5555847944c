"""Settings of the Scan2Map MOS predictor (MapMOS's defaults)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator


class MOSConfig(BaseModel):
    """How points become network input.

    voxel_size: 4D voxel edge in space, metres (time has one slice per step).
    max_range: range crop in metres from the sensor; points not closer than this are not given to the
        network and get logit 0 (see `ScanToMapMOS.predict`). None feeds every point (MapMOS's KITTI configs).
    min_range: points not farther than this, metres, are treated like points beyond `max_range` (the crop
        keeps min_range < |p| < max_range: `mosmap_common.within_range`).
    device: torch device the network runs on ("cpu", "cuda", "cuda:1", ...); not stored in checkpoints.
    """

    model_config = ConfigDict(extra="forbid")

    voxel_size: float = Field(0.1, gt=0)
    max_range: float | None = Field(50.0, gt=0)
    min_range: float = Field(0.0, ge=0)
    device: str = "cpu"

    @model_validator(mode="after")
    def _ranges_ordered(self) -> MOSConfig:
        if self.max_range is not None and self.min_range >= self.max_range:
            raise ValueError(f"min_range {self.min_range} must be below max_range {self.max_range}")
        return self

    def stored(self) -> dict:
        """The fields a checkpoint keeps (everything but the runtime device)."""
        return self.model_dump(exclude={"device"})
