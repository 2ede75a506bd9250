"""Reading and writing frames, recordings and label formats.

Start at `sources.open_source` (any SOURCE → `Frame`s; `source_api` holds the `Source` interface and
`SourceOptions`, `kinds` tells what a path is). `recording/` reads bags and MCAP logs, `writers/` writes them (and
Foxglove logs), `formats/` converts label formats; `images`, `intrinsics`, `extrinsics` read single files.
"""
