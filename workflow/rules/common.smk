# Loads and validates the workflow config: which profile (conf/profile/NAME.yaml) to run.
# The sweep axes themselves are read from conf/, never repeated here.
import sys
from pathlib import Path

from omegaconf import OmegaConf

PYTHON = sys.executable
CONF = Path(workflow.basedir) / "conf"
PROFILES = sorted(p.stem for p in (CONF / "profile").glob("*.yaml"))

config.setdefault("profile", "smoke")
if config["profile"] not in PROFILES:
    raise ValueError(f"config profile={config['profile']!r} is unknown; allowed: {', '.join(PROFILES)}")
PROFILE = OmegaConf.load(CONF / "profile" / f"{config['profile']}.yaml")
RESULTS = Path(config.get("results", "results"))


def stage_overrides(section: str) -> list[str]:
    """The profile's overrides for one stage config group, as Hydra key=value arguments."""
    values = PROFILE.get(section, {})
    return [f"{section}.{key}={value}" for key, value in values.items()]
