"""Output sinks: each takes FrameResults one at a time and finalises its file on exit."""
