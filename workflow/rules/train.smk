# Stage 4: one NeRF per object and configuration, then its evaluation.
#
# By default (--config train_batch=4) a job trains up to 4 runs of one dataset and split in one
# process (objnerf.train.batch), so that the imports are paid once a job. A rule's outputs are a
# fixed list, so each batch is a rule of its own, train_0, train_1, ...: each writes its runs'
# folders, one log and one benchmark file (named after its first run, +K for the K after it).
# train_batch=1 is the rule train: a job a run.

if TRAIN_BATCH == 1:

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

else:
    for index, batch in enumerate(study.train_batches(RUNS, TRAIN_BATCH)):

        rule:
            name:
                f"train_{index:03d}"
            input:
                RESULTS / batch.dataset,
            output:
                [directory(RESULTS / run.run_dir) for run in batch.runs],
            log:
                RESULTS / "logs" / "train" / f"{batch.name}.log",
            benchmark:
                RESULTS / "benchmarks" / "train" / f"{batch.name}.tsv"
            params:
                python=PYTHON,
                args=batch_args(batch),
            threads: measured_threads("train")
            resources:
                **measured("train", runs=len(batch.runs)),
            conda:
                "../envs/objnerf.yaml"
            shell:
                "{params.python:q} -m objnerf.train.batch {params.args} 2> {log:q}"
