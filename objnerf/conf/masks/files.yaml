defaults: [files_schema, _self_]
dir: ???   # folder of uint16 instance PNGs named like the dataset's frames (0000.png, ...)
