# Stage 4: one NeRF per object and configuration, then its evaluation.
#
# A job trains up to train_batch runs (default 4) of one dataset and split, one after another in
# one process (objnerf.train.batch), so that the imports are paid once a job. A rule's outputs are
# a fixed list, so each batch is a rule of its own: train_000, train_001, ... in the order of
# objnerf.workflow.train_batches (the numbers change with the profile's runs; each rule's log and
# benchmark file are named after its first run, +K for the K runs after it). train_batch=1 is the
# rule train, a job a run. Both run the same command, so switching between them retrains nothing.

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
            args=lambda wc, input, output, threads: run_overrides(input[0], output[0], wc.split, wc.run, threads),
        threads: measured_threads("train")
        resources:
            **measured("train"),
        conda:
            "../envs/objnerf.yaml"
        shell:
            "{params.python:q} -m objnerf.train.batch {params.args} 2> {log:q}"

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
