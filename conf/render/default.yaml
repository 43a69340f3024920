defaults: [default_schema, _self_]
width: 640
height: 480
samples: 16
threads: 0           # 0: every core
texture_size: 1024   # pixels per side of each procedural texture
