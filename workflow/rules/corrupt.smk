# Stages 2 and 3: the poses and masks training sees. One dataset per noise level and seed,
# shared by every run that needs it.

rule poses:
    input:
        RESULTS / "datasets" / "{scene}" / "render",
    output:
        directory(RESULTS / "datasets" / "{scene}" / "poses_{poses}"),
    log:
        RESULTS / "logs" / "poses" / "{scene}" / "{poses}.log",
    benchmark:
        RESULTS / "benchmarks" / "poses" / "{scene}" / "{poses}.tsv"
    params:
        python=PYTHON,
        args=lambda wc, threads: quoted(study.poses_args(wc.poses, threads)),
    threads: measured_threads("poses")
    resources:
        **measured("poses"),
    conda:
        "../envs/objnerf.yaml"
    shell:
        "{params.python:q} -m objnerf.poses in_dir={input:q} out_dir={output:q} {params.args} 2> {log:q}"


rule masks:
    input:
        RESULTS / "datasets" / "{scene}" / "poses_{poses}",
    output:
        directory(RESULTS / "datasets" / "{scene}" / "poses_{poses}__masks_{masks}"),
    log:
        RESULTS / "logs" / "masks" / "{scene}" / "{poses}__{masks}.log",
    benchmark:
        RESULTS / "benchmarks" / "masks" / "{scene}" / "{poses}__{masks}.tsv"
    params:
        python=PYTHON,
        args=lambda wc: quoted(study.masks_args(wc.masks)),
    threads: measured_threads("masks")
    resources:
        **measured("masks"),
    conda:
        "../envs/objnerf.yaml"
    shell:
        "{params.python:q} -m objnerf.masks in_dir={input:q} out_dir={output:q} {params.args} 2> {log:q}"
