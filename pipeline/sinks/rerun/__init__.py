"""FrameResults → a rerun recording: an .rrd file, a spawned viewer and/or gRPC viewers.

`sink` logs (what goes where, when), `transport` opens the outputs (file, spawn, connect,
serve-web, ports, memory limits), `blueprint` is the layout a recording opens with, `scalars` the
plots' series and their buffered columns, `depth` the reduced depth image and its pinhole.
"""

from pipeline.sinks.rerun.blueprint import blueprint
from pipeline.sinks.rerun.depth import depth_mm
from pipeline.sinks.rerun.scalars import series_entity
from pipeline.sinks.rerun.sink import RerunSink

__all__ = ["RerunSink", "blueprint", "depth_mm", "series_entity"]
