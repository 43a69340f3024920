# A user's own capture: `snakemake --cores all user_scene --config scene=PATH format=colmap
# instances=DIR [depths=DIR depth_scale=0.001] [objects=FILE.json] [name=NAME] [train_overrides="..."]`.
# Ingest it, train one NeRF per object it names (the objects are known once it is ingested,
# hence the checkpoint), and report on the held-out frames. Everything lands in results/user/NAME/.

checkpoint ingest_user_scene:
    output:
        directory(RESULTS / "user" / "{name}" / "data"),
    log:
        RESULTS / "logs" / "user" / "{name}" / "ingest.log",
    benchmark:
        RESULTS / "benchmarks" / "user" / "{name}" / "ingest.tsv"
    params:
        python=PYTHON,
        args=lambda wc: quoted(study.ingest_args(user_scene())),
    threads: measured_threads("ingest_user_scene")
    resources:
        **measured("ingest_user_scene"),
    conda:
        "../envs/objnerf.yaml"
    shell:
        "{params.python:q} -m objnerf.ingest out_dir={output:q} {params.args} 2> {log:q}"


rule train_user_object:
    input:
        RESULTS / "user" / "{name}" / "data",
    output:
        directory(RESULTS / "user" / "{name}" / "runs" / "{object}"),
    log:
        RESULTS / "logs" / "user" / "{name}" / "train_{object}.log",
    benchmark:
        RESULTS / "benchmarks" / "user" / "{name}" / "train_{object}.tsv"
    params:
        python=PYTHON,
        args=lambda wc, threads: quoted(study.user_train_args(user_scene(), ingested_has_depth(wc.name), threads)),
    threads: measured_threads("train_user_object")
    resources:
        **measured("train_user_object"),
    conda:
        "../envs/objnerf.yaml"
    shell:
        "{params.python:q} -m objnerf.train data={input:q} object={wildcards.object:q} out_dir={output:q} {params.args} 2> {log:q}"


rule report_user_scene:
    input:
        user_object_runs,
    output:
        RESULTS / "user" / "{name}" / "report" / "index.md",
    log:
        RESULTS / "logs" / "user" / "{name}" / "report.log",
    benchmark:
        RESULTS / "benchmarks" / "user" / "{name}" / "report.tsv"
    params:
        python=PYTHON,
        folder=lambda wc: RESULTS / "user" / wc.name,
    threads: measured_threads("report_user_scene")
    resources:
        **measured("report_user_scene"),
    conda:
        "../envs/objnerf.yaml"
    shell:
        "{params.python:q} -m objnerf.report step=user results={params.folder:q} 2> {log:q}"


rule user_scene:
    input:
        lambda wc: RESULTS / user_scene().folder / "report" / "index.md",
