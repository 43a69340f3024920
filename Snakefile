# objnerf workflow: `snakemake --cores all reproduce_all [--config profile=paper]`.
# The study (experiments, axes, profiles) is read from objnerf/conf/ by objnerf.workflow.
include: "workflow/rules/common.smk"
include: "workflow/rules/render.smk"
include: "workflow/rules/corrupt.smk"
include: "workflow/rules/train.smk"
include: "workflow/rules/report.smk"
include: "workflow/rules/user.smk"


rule reproduce_all:
    input:
        RESULTS / "metrics.csv",
        rules.report.output,
    default_target: True
