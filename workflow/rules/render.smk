# Stage 1: one render per scene and camera rig, shared by every run that uses it.

rule render:
    output:
        directory(RESULTS / "datasets" / "{scene}" / "render"),
    log:
        RESULTS / "logs" / "render" / "{scene}.log",
    benchmark:
        RESULTS / "benchmarks" / "render" / "{scene}.tsv"
    params:
        python=PYTHON,
        args=lambda wc: quoted(study.render_args(wc.scene, PROFILE, EXPERIMENTS)),
    threads: measured_threads("render")
    resources:
        **measured("render"),
    conda:
        "../envs/objnerf.yaml"
    shell:
        "{params.python:q} -m objnerf.render out_dir={output:q} {params.args} render.threads={threads} 2> {log:q}"
