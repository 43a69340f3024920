# Stage 1: one render per scene and camera rig, shared by every run that uses it.

rule render_single:
    output:
        directory(RESULTS / "datasets" / "single-{object}-r{radius}" / "render"),
    log:
        RESULTS / "logs" / "render" / "single-{object}-r{radius}.log",
    params:
        overrides=lambda wc: ["scene=single", f"scene.object={wc.object}", "cameras=hemisphere",
                              f"cameras.radius={wc.radius}", *stage_overrides("render"),
                              *stage_overrides("cameras")],
    threads: workflow.cores
    shell:
        "{PYTHON:q} -m objnerf.render out_dir={output:q} {params.overrides} render.threads={threads} 2> {log:q}"
