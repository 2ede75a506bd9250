"""`harvest run`'s pipeline: segment → model-fruits → build-octree → plan on every frame, with a report.

Start at `run.py` (`run_pipeline`, and its docstring: the stages, the two octree modes, resume). Beside it:
`config.py` (RunConfig, the names of DIR's files), `stages.py` (one frame through every stage; the octree's and the
plan's end), `resume.py` (what an earlier run left), `summary.py` (summary.json), `views.py` (workspace views and
scene.mcap), `report.py` (overlays and report.html). Nothing is imported here, so `import harvestcli.core.pipeline`
stays light.
"""
