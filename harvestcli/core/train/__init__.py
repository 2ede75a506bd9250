"""Training (`harvest train`): start at `detector.train` (the epoch loop), whose settings are
`config.TrainConfig`. The loop's parts: `config` (settings, --init, --resume), `data` (the datasets),
`start` (a new run's network), `schedule` (learning rate), `validate` (a detector's validation),
`segmenter` (what DaSNet-v1/v2 do differently), `state` (seeds and RNG state), `distributed` (torchrun),
`run_folder` (the files a run writes) and `plots` (its pictures). Builds on `core.nn`, which never imports it.
"""
