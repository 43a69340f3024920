# objnerf workflow: `snakemake --cores all reproduce_all [--config profile=paper]`.
include: "workflow/rules/common.smk"
include: "workflow/rules/render.smk"

NOT_BUILT_YET = "poses, masks, train, report (issues 4-7)"


rule reproduce_all:
    input:
        expand(RESULTS / "datasets" / "single-{object}-r0.6" / "render", object=PROFILE.objects),
    run:
        print(f"built: renders {', '.join(map(str, input))}")
        print(f"not built yet: {NOT_BUILT_YET}")
