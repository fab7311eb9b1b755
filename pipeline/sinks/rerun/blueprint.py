"""The rerun layout a recording opens with: the camera with its people and the depth on top,
the 3D scene and the plots below; and sending it without the SDK's per-call leak."""

from __future__ import annotations

import rerun as rr
import rerun.blueprint as rrb

from pipeline.core.types import StereoRig
from pipeline.sinks.names import (
    ENTITY_ALERTS,
    ENTITY_CAMERA,
    ENTITY_CLOSING,
    ENTITY_DEPTH_CAMERA,
    ENTITY_DISTANCE,
    ENTITY_LATENCY,
    ENTITY_SYNC,
    ENTITY_TIMING,
    ENTITY_TTC,
    ENTITY_WORLD,
    TIMELINE_VIDEO,
)


def blueprint(rig: StereoRig) -> rrb.Blueprint:
    """The layout: image + boxes and depth on top (large), 3D scene and plots below.

    The side panels start collapsed (one click opens them) so the views get the window.
    """
    # fixed to the image, so boxes reaching past its border do not zoom the view out
    bounds = rrb.VisualBounds2D(x_range=[0, rig.width_px], y_range=[0, rig.height_px])
    image = rrb.Spatial2DView(name="left (rectified) + people", origin=ENTITY_CAMERA, visual_bounds=bounds)
    # the depth image, colour-mapped (near is blue), under its own smaller pinhole
    depth = rrb.Spatial2DView(name="depth (colour-mapped)", origin=ENTITY_DEPTH_CAMERA)
    scene = rrb.Spatial3DView(
        name="3D (left camera frame, metres)",
        origin=ENTITY_WORLD,
        # above, behind and left of the camera (y is down), so the spread in depth is visible
        eye_controls=rrb.EyeControls3D(
            position=(-2.5, -3.0, -2.5), look_target=(0.0, 0.5, 4.5), eye_up=(0.0, -1.0, 0.0)
        ),
    )
    # no legend: a plot slot's line is drawn in the colour of each person it carried in turn (their
    # box's), while a legend would name one of them for the whole line
    distance = rrb.TimeSeriesView(
        name="distance (m)", origin=ENTITY_DISTANCE, plot_legend=rrb.PlotLegend(visible=False)
    )
    closing = rrb.TimeSeriesView(
        name="closing speed (m/s, + approaching)", origin=ENTITY_CLOSING, plot_legend=rrb.PlotLegend(visible=False)
    )
    ttc = rrb.TimeSeriesView(name="time to collision (s)", origin=ENTITY_TTC, plot_legend=rrb.PlotLegend(visible=False))
    sync = rrb.TimeSeriesView(name="sync residual (ms)", origin=ENTITY_SYNC, plot_legend=rrb.PlotLegend(visible=False))
    # live runs add the age of each result's pair to the stage times it is made of
    timing = rrb.TimeSeriesView(name="stage time, age (ms)", contents=[f"{ENTITY_TIMING}/**", ENTITY_LATENCY])
    alerts = rrb.TextLogView(name="alerts", origin=ENTITY_ALERTS)
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(image, depth, column_shares=[1, 1]),
            rrb.Horizontal(
                scene,
                rrb.Vertical(distance, rrb.Horizontal(closing, ttc), row_shares=[3, 2]),
                rrb.Vertical(sync, timing, alerts),
                column_shares=[2, 2, 1],
            ),
            row_shares=[3, 2],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=TIMELINE_VIDEO),
    )


def send_blueprint(stream: rr.RecordingStream, layout: rrb.Blueprint, application_id: str) -> None:
    """`stream.send_blueprint(layout)` without its leak: rerun 0.41 logs the layout through a helper
    stream that its own memory sink keeps alive, two threads and a few MB per call, forever. A
    rolling recording sends one per part, so the helper is made here and disconnected once sent."""
    helper = rr.RecordingStream._from_native(
        rr.bindings.new_blueprint(
            application_id=application_id, make_default=False, make_thread_default=False, default_enabled=True
        )
    )
    try:
        helper.set_time("blueprint", sequence=0)
        layout._log_to_stream(helper)
        rr.bindings.send_blueprint(helper.memory_recording().storage, True, True, recording=stream.to_native())
    finally:
        helper.disconnect()
