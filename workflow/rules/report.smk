# Stage 5: every run's metrics in one table, then the paper's Table II and figures.

rule aggregate:
    input:
        run_dirs(),
    output:
        RESULTS / "metrics.csv",
    log:
        RESULTS / "logs" / "aggregate.log",
    benchmark:
        RESULTS / "benchmarks" / "aggregate.tsv"
    params:
        python=PYTHON,
        study=config["profile"],
        results=RESULTS,
    threads: measured_threads("aggregate")
    resources:
        **measured("aggregate"),
    conda:
        "../envs/objnerf.yaml"
    shell:
        "{params.python:q} -m objnerf.report step=aggregate study={params.study} results={params.results:q} 2> {log:q}"


rule report:
    input:
        RESULTS / "metrics.csv",
    output:
        table_md=report(RESULTS / "report" / "table2.md", caption="../../workflow/report/table2.rst", category="Tables"),
        table_tex=RESULTS / "report" / "table2.tex",
        baseline=report(RESULTS / "report" / "baseline.png", caption="../../workflow/report/baseline.rst", category="Figures"),
        baseline_svg=RESULTS / "report" / "baseline.svg",
        instance_noise=report(RESULTS / "report" / "instance_noise.png", caption="../../workflow/report/instance_noise.rst", category="Figures"),
        instance_noise_svg=RESULTS / "report" / "instance_noise.svg",
        pose_noise=report(RESULTS / "report" / "pose_noise.png", caption="../../workflow/report/pose_noise.rst", category="Figures"),
        pose_noise_svg=RESULTS / "report" / "pose_noise.svg",
        mask_robust=report(RESULTS / "report" / "mask_robust.png", caption="../../workflow/report/mask_robust.rst", category="Figures"),
        mask_robust_svg=RESULTS / "report" / "mask_robust.svg",
        surface=RESULTS / "report" / "surface.md",
        qualitative=report(RESULTS / "report" / "qualitative.png", caption="../../workflow/report/qualitative.rst", category="Figures"),
        qualitative_svg=RESULTS / "report" / "qualitative.svg",
        findings=RESULTS / "report" / "findings.md",
    log:
        RESULTS / "logs" / "report.log",
    benchmark:
        RESULTS / "benchmarks" / "report.tsv"
    params:
        python=PYTHON,
        study=config["profile"],
        results=RESULTS,
        allow_mixed=config["allow_mixed"],
    threads: measured_threads("report")
    resources:
        **measured("report"),
    conda:
        "../envs/objnerf.yaml"
    shell:
        "{params.python:q} -m objnerf.report step=figures study={params.study} results={params.results:q} "
        "allow_mixed={params.allow_mixed} 2> {log:q}"
