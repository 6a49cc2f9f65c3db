"""The world: rig generation, markers, rendering, evaluation, experiments, frame source."""
