# Stage 5: every run's metrics in one table, then the paper's Table II and figures.

rule aggregate:
    input:
        run_dirs(),
    output:
        RESULTS / "metrics.csv",
    log:
        RESULTS / "logs" / "aggregate.log",
    params:
        python=PYTHON,
        study=config["profile"],
        results=RESULTS,
    conda:
        "../envs/objnerf.yaml"
    shell:
        "{params.python:q} -m objnerf.report step=aggregate study={params.study} results={params.results:q} 2> {log:q}"


rule report:
    input:
        RESULTS / "metrics.csv",
    output:
        table_md=RESULTS / "report" / "table2.md",
        table_tex=RESULTS / "report" / "table2.tex",
        baseline=report(RESULTS / "report" / "baseline.png", caption="../../workflow/report/baseline.rst", category="Figures"),
        instance_noise=report(RESULTS / "report" / "instance_noise.png", category="Figures"),
        pose_noise=report(RESULTS / "report" / "pose_noise.png", category="Figures"),
        mask_robust=report(RESULTS / "report" / "mask_robust.png", category="Figures"),
        surface=RESULTS / "report" / "surface.md",
        qualitative=report(RESULTS / "report" / "qualitative.png", category="Figures"),
    log:
        RESULTS / "logs" / "report.log",
    params:
        python=PYTHON,
        study=config["profile"],
        results=RESULTS,
    conda:
        "../envs/objnerf.yaml"
    shell:
        "{params.python:q} -m objnerf.report step=figures study={params.study} results={params.results:q} 2> {log:q}"
