# Stage 4: one NeRF per object and configuration, then its evaluation.

rule train:
    input:
        RESULTS / "datasets" / "{scene}" / "poses_{poses}__masks_{masks}",
    output:
        directory(RESULTS / "runs" / "{scene}" / "poses_{poses}__masks_{masks}" / "{split}" / "{run}"),
    log:
        RESULTS / "logs" / "train" / "{scene}" / "{poses}__{masks}" / "{split}" / "{run}.log",
    benchmark:
        RESULTS / "benchmarks" / "train" / "{scene}" / "{poses}__{masks}" / "{split}" / "{run}.tsv"
    params:
        python=PYTHON,
        args=lambda wc, threads: quoted(study.train_args(wc.split, wc.run, PROFILE, threads)),
    threads: measured_threads("train")
    resources:
        **measured("train"),
    conda:
        "../envs/objnerf.yaml"
    shell:
        "{params.python:q} -m objnerf.train data={input:q} out_dir={output:q} {params.args} 2> {log:q}"
