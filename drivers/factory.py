"""One place that turns a `[[cameras]]` entry into a Camera: driver "v4l2", "aravis" or "mock".

Drivers are imported lazily: Aravis needs PyGObject, and the product imports hw_mocks only for a
camera the configuration marks `driver = "mock"` (simulation).
"""

from __future__ import annotations

import logging
from typing import Any

from appliance.config import CameraConfig
from appliance.errors import ConfigError
from appliance.log import log_event
from drivers.base import Camera, CameraUnavailable

log = logging.getLogger("courtside.drivers.factory")

DRIVERS = ("v4l2", "aravis", "mock")


def make_camera(
    cam: CameraConfig, apply_controls: bool = True, zero_copy: bool = False, frames_held: int = 0
) -> Camera:
    """The Camera for `cam`, not yet opened. Without apply_controls an Aravis camera keeps its
    exposure and gain (that driver sets them while opening); fps 0 keeps the camera's rate.
    zero_copy=True lets V4L2 frames view the driver's buffers (valid until the next read) instead of
    owning a copy: only for consumers that are done with a frame before reading the next.
    frames_held: how many frames the consumer may hold at once (the recorder's queue); Aravis frames
    are views of pooled buffers, so its pool must be larger than that or the camera starves."""
    if cam.driver == "v4l2":
        from drivers.v4l2 import V4L2Camera

        return V4L2Camera(
            cam.name,
            cam.address,
            width=cam.width,
            height=cam.height,
            pixel_format=cam.pixel_format,
            fps=cam.fps,
            field_split=cam.field_split,
            gain_db_per_unit=cam.gain_db_per_unit,
            buffers=cam.buffers,
            copy=not zero_copy,
        )
    if cam.driver == "aravis":
        from drivers.aravis import AravisCamera

        return AravisCamera(
            cam.address,
            name=cam.name,
            width=cam.width,
            height=cam.height,
            fps=cam.fps if cam.fps > 0 else None,
            exposure_us=cam.exposure_us if apply_controls else None,
            gain_db=cam.gain_db if apply_controls else None,
            pixel_format=cam.pixel_format,
            packet_size=cam.packet_size,
            heartbeat_timeout_ms=cam.heartbeat_timeout_ms,
            trigger_mode=cam.trigger_mode,
            n_buffers=max(cam.buffers, frames_held + 4),
        )
    if cam.driver == "mock":
        return _make_mock(cam)
    raise ConfigError(f"camera {cam.name!r}: unknown driver {cam.driver!r}", hint=f"use one of: {', '.join(DRIVERS)}")


def _make_mock(cam: CameraConfig) -> Camera:
    from hw_mocks.camera import MockCamera  # simulation only, on request
    from hw_mocks.presets import make_world

    resolution = {(1280, 720): "720p", (1920, 1080): "1080p"}.get((cam.width, cam.height))
    size: dict[str, Any] = {"resolution": resolution} if resolution else {"width": cam.width, "height": cam.height}
    world = make_world(cam.sim.preset, cam.sim.seed, camera=cam.sim.viewpoint, period_s=cam.sim.period_s, **size)
    return MockCamera(world, name=cam.name, fps=cam.fps, exposure_us=cam.exposure_us, gain_db=cam.gain_db,
                      buffers=cam.buffers)


def open_camera(
    cam: CameraConfig, apply_controls: bool = True, zero_copy: bool = False, frames_held: int = 0
) -> Camera:
    """Make and open the camera for `cam`; with apply_controls, set its exposure and gain."""
    camera = make_camera(cam, apply_controls, zero_copy, frames_held)
    camera.open()
    if apply_controls and cam.driver != "aravis":  # the Aravis driver applies them while opening
        try:
            apply_camera_controls(camera, cam)
        except BaseException:
            camera.close()
            raise
    return camera


def apply_camera_controls(camera: Camera, cam: CameraConfig) -> dict[str, float]:
    """Set exposure and gain from the config; returns what the camera applied."""
    applied: dict[str, float] = {}
    for name, value in (("exposure_us", cam.exposure_us), ("gain_db", cam.gain_db)):
        try:
            applied[name] = camera.controls.set(name, value)
        except CameraUnavailable:
            if name == "gain_db" and value == 0.0:  # no gain control and none asked for
                continue
            raise
    log_event(log, "camera_controls_applied", camera=cam.name, **applied)
    return applied
