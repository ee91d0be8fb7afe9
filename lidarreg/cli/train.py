"""``lidarreg train``: train any registered network (a recipe, or one of your own) from a YAML config."""

from __future__ import annotations

import math
from pathlib import Path
from typing import List, Optional

import typer

from ._app import UserError, app, echo_json, user_errors

_HELP = """Train a network from a YAML config; --resume continues a run exactly.

Write the complete default config, edit it, then train, in chunks if you like:
lidarreg train --dump-config --model regformer_pp_kitti > train.yaml;
lidarreg train train.yaml --max-minutes 60;
lidarreg train train.yaml --resume --max-minutes 60.

Example: lidarreg train configs/regformer_pp_kitti_sim.yaml --resume --max-steps 500

The run folder (checkpoint.dir, or --out) receives config.yaml, metrics.jsonl,
tensorboard/, checkpoints/last.pt (written atomically) and the exported model
(checkpoint.export, read by lidarreg.load_model and by --checkpoint of the commands).

A network of your own: register its builder with @lidarreg.register_model (or
@recipes.register_model) in a module, and name that module in the config's model.imports
(or with --import); model.name is the builder's name, model.overrides its keyword arguments.

Several processes (DDP): torchrun --nproc_per_node=4 -m lidarreg train train.yaml;
data.batch_size is the batch over all processes.
"""


@app.command(help=_HELP)
def train(
    config: Optional[Path] = typer.Argument(None, metavar="CONFIG.yaml", show_default=False,
                                           help="YAML training config (see --dump-config)"),
    resume: bool = typer.Option(False, "--resume", help="continue the run in the run folder from checkpoints/last.pt"),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", min=1,
                                            help="stop after this many steps of this call (checkpoint written)"),
    max_minutes: Optional[float] = typer.Option(None, "--max-minutes", min=0.0,
                                                help="stop after this many minutes of this call (checkpoint written)"),
    out: Optional[Path] = typer.Option(None, "--out", help="run folder (instead of checkpoint.dir)"),
    assignments: List[str] = typer.Option([], "--set", help="change a config value, e.g. --set optim.lr=5e-4"),
    dump_config: bool = typer.Option(False, "--dump-config",
                                     help="print the complete config (the defaults, or CONFIG completed) and exit"),
    model: Optional[str] = typer.Option(None, "--model", help="with --dump-config and no CONFIG: the model's name"),
    imports: List[str] = typer.Option([], "--import", show_default=False,
                                      help="a module (or .py file) that registers networks: added to model.imports"),
    progress: Optional[bool] = typer.Option(None, "--progress/--no-progress",
                                            help="progress bar (default: logging.progress)", show_default=False),
    as_json: bool = typer.Option(False, "--json", help="print the result as JSON"),
) -> None:
    from ..train import config as C
    from .register import import_modules

    import_modules(imports)  # before the config is read: it may name a network they register
    with user_errors("train config"):
        if config is None:
            if not dump_config:
                raise UserError("missing CONFIG.yaml (lidarreg train --dump-config > train.yaml writes one)")
            cfg = C.default_config(model or "regformer_pp_kitti", tuple(imports))
            imports = []
        else:
            if model is not None:
                raise UserError("--model is for --dump-config without CONFIG (set model.name in the config)")
            cfg = C.load_config(config)
        if imports:  # recorded in the run's config.yaml, so that --resume finds the network too
            cfg = cfg.override(model={"imports": [*cfg.model.imports, *(i for i in imports if i not in cfg.model.imports)]})
        if assignments:
            cfg = C.apply_overrides(cfg, list(assignments))
        if out is not None:
            cfg = cfg.override(checkpoint={"dir": str(out)})
    if dump_config:
        typer.echo(C.dump_config(cfg), nl=False)
        return

    from ..train import Trainer

    with user_errors():
        trainer = Trainer(cfg, resume=resume, progress=progress)
    try:
        result = trainer.fit(max_steps=max_steps, max_minutes=max_minutes)
    finally:
        trainer.close()
    if not trainer.is_main:
        return
    if as_json:
        echo_json(result.to_dict())
        return
    status = "finished" if result.finished else f"stopped ({result.stopped_by}); continue with --resume"
    loss = result.metrics.get("loss")
    speed = result.seconds_per_step
    typer.echo(f"step {result.step}/{result.total_steps}: {status}"
               + (f"; loss {loss:.4f}" if loss is not None else "")
               + (f"; {speed:.2f} s/step" if math.isfinite(speed) else ""))
    typer.echo(f"checkpoint: {result.checkpoint}\nmodel: {result.export}")
