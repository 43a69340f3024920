"""How every stage becomes a Hydra app with docs/interface.md's error behaviour.

``python -m objnerf.STAGE key=value ...`` composes ``objnerf/conf/STAGE.yaml`` against the structured
configs of :mod:`objnerf.config`, runs the stage, and turns an :class:`ObjnerfError` into one line
on stderr and exit status 2 (no traceback; the stage has already removed anything partial).
"""

from __future__ import annotations

import contextlib
import functools
import gc
import sys
from pathlib import Path
from typing import Any, Callable, Iterator

from omegaconf import DictConfig

from objnerf import config as schemas
from objnerf.errors import ObjnerfError

CONF_DIR = Path(__file__).resolve().parent / "conf"  # package data: found in a wheel install too
EXIT_BAD_INPUT = 2


def fail(message: str) -> None:
    print(f"error: {message}", file=sys.stderr)
    sys.exit(EXIT_BAD_INPUT)


def stage_main(config_name: str) -> Callable[[Callable[[DictConfig], Any]], Callable[[], None]]:
    """Decorate ``run(cfg)`` into the stage's command-line entry point."""
    import hydra

    def decorate(run: Callable[[DictConfig], Any]) -> Callable[[], None]:
        @functools.wraps(run)
        def task(cfg: DictConfig) -> None:
            try:
                run(cfg)
            except ObjnerfError as err:
                fail(str(err))

        def main() -> None:
            with collection_after_imports():
                schemas.register()
                hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name=config_name)(task)()

        return main

    return decorate


@contextlib.contextmanager
def collection_after_imports() -> Iterator[None]:
    """Around a stage's work, once its imports are done: where ``objnerf.startup`` held garbage
    collection off for them, turn it back on with their objects kept out of every later pass
    (``gc.freeze``), and at the end the work's too, so that the collector's pass at exit skips them."""
    startup = sys.modules.get("objnerf.startup")
    from_shim = startup is not None and startup.held
    if from_shim:
        startup.held = False
        gc.enable()
        gc.freeze()
    yield
    if from_shim:
        gc.freeze()


def compose(config_name: str, overrides: list[str] | None = None) -> DictConfig:
    """The config a stage would see for ``overrides``, for tests and the workflow."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    schemas.register()
    GlobalHydra.instance().clear()
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
        cfg = hydra_compose(config_name=config_name, overrides=list(overrides or []))
    return cfg
