"""``patchalign train`` and ``patchalign cache-features``.

    patchalign train --preset NAME --data STORE --out DIR [--max-steps N] [--resume DIR]
                     [--set section.field=value ...]

The smoke preset writes its own synthetic store into OUT when --data is omitted.

--resume DIR takes a run folder (continues from its checkpoints/last, or from the newest
complete checkpoint if 'last' is missing) or one checkpoint folder. Without --preset/--config
the run continues with the checkpoint's own configuration (--set and --max-steps still apply);
--out then defaults to the checkpoint's run folder. Only run-control fields may change on
resume; a different model/data/optimiser setting is refused, naming the fields.

Multi-GPU: torchrun --nproc_per_node=N -m patchalign train ... (DDP; the global batch is
optim.batch_size x N x optim.grad_accumulation).
"""

from __future__ import annotations

import argparse
import json
import logging
import textwrap
from pathlib import Path

from patchalign.errors import InvalidInputError

log = logging.getLogger(__name__)


def build_config(args: argparse.Namespace):
    """The TrainConfig of a command line: --config, or --preset, or (resuming with neither) the
    checkpoint's own configuration; then --data, --max-steps, --budget-minutes and --set."""
    from patchalign.train import checkpoint as ckpt
    from patchalign.train.config import TrainConfig, apply_overrides, load_preset

    resume = getattr(args, "resume", None)
    if args.config:
        config = TrainConfig.load(args.config)
    elif args.preset is None and resume:
        config = TrainConfig.from_dict(ckpt.read_checkpoint_config(ckpt.resolve_checkpoint(resume))["train_config"])
    else:
        config = load_preset(args.preset or "smoke")
    overrides = list(args.set or [])
    if args.data:
        overrides.append(f"data.store={json.dumps(str(args.data))}")
    if args.max_steps is not None:
        overrides.append(f"max_steps={args.max_steps}")
    if getattr(args, "budget_minutes", None) is not None:
        overrides.append(f"time_budget_minutes={args.budget_minutes}")
    return apply_overrides(config, overrides)


def run_train(args: argparse.Namespace) -> int:
    from patchalign.train.trainer import Trainer

    if args.out is None:
        if args.resume is None:
            raise InvalidInputError("--out DIR is required (it may only be omitted with --resume)")
        args.out = str(run_folder_of(args.resume))
    config = build_config(args)
    if config.data.store is None and args.resume is None:
        if (args.preset or "smoke") != "smoke" or args.config:
            raise InvalidInputError("--data STORE is required (only the smoke preset makes its own synthetic store)")
        from patchalign.data import make_synthetic_store

        store_path = Path(args.out) / "synthetic_store"
        if not store_path.exists():
            log.info("smoke preset: writing a synthetic store to %s", store_path)
            make_synthetic_store(store_path, episodes=8, image_size=config.model.image_size, seed=config.seed,
                                 mode="keyframe" if config.data.mode == "keypose" else "dense")
        from patchalign.train.config import apply_overrides

        config = apply_overrides(config, [f"data.store={json.dumps(str(store_path))}"])
    trainer = Trainer(config, args.out, resume=args.resume)
    summary = trainer.fit()
    print(json.dumps(summary, indent=2))
    return 0


def run_folder_of(resume: str) -> Path:
    """The run folder of ``--resume``: the folder itself, or OUT for OUT/checkpoints/<step>."""
    from patchalign.train import checkpoint as ckpt

    folder = ckpt.resolve_checkpoint(resume)
    given = Path(resume)
    if (given / ckpt.STATE_NAME).is_file():  # a checkpoint folder: OUT/checkpoints/<step>
        return folder.parent.parent
    return given


def run_cache(args: argparse.Namespace) -> int:
    from patchalign.data import EpisodeStore
    from patchalign.train.feature_cache import FeatureCache, sampler_config_for

    config = build_config(args)
    if config.data.store is None:
        raise InvalidInputError("--data STORE is required")
    store = EpisodeStore.open(config.data.store, on_corrupt="skip" if config.data.skip_corrupt else "raise")
    # The same folder and storage dtype the trainer will look in with feature_cache=auto (or a folder).
    folder = args.out or (None if config.feature_cache in ("off", "auto") else config.feature_cache)
    cache = FeatureCache.for_training(store, sampler_config_for(config), config.model, folder=folder, build=True,
                                      dtype=config.feature_cache_dtype, progress=config.progress)
    print(f"feature cache ready: {cache.folder}")
    return 0


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", help="preset name (patchalign/configs/NAME.json; default: smoke, or the "
                        "checkpoint's configuration when resuming)")
    parser.add_argument("--config", help="a full TrainConfig JSON instead of a preset")
    parser.add_argument("--data", help="episode store")
    parser.add_argument("--max-steps", type=int)
    parser.add_argument("--set", action="append", metavar="FIELD=VALUE",
                        help="override any field, e.g. --set model.embedding_dim=192 --set optim.lr=3e-4")


def register(subparsers) -> None:
    from patchalign.train.config import describe_fields, preset_names

    epilog = "presets: " + ", ".join(preset_names()) + "\n\nfields (defaults):\n" + describe_fields()
    train = subparsers.add_parser(
        "train", help="train a policy", formatter_class=argparse.RawDescriptionHelpFormatter,
        description=textwrap.dedent(__doc__), epilog=epilog,
    )
    _common(train)
    train.add_argument("--out", help="run folder (checkpoints/, tensorboard/, metrics.jsonl); "
                       "default with --resume: the checkpoint's run folder")
    train.add_argument("--resume", help="a run folder (continues from its checkpoints/last) or a checkpoint folder")
    train.add_argument("--budget-minutes", type=float,
                       help="stop after this much training time (with --set schedule_horizon=\"budget\" the "
                            "learning-rate schedule is planned to end with it; runs given one --set schedule_peers=FOLDER "
                            "all end at the slowest one's plan)")
    train.set_defaults(func=run_train)

    cache = subparsers.add_parser("cache-features", help="precompute frozen CLIP features of a store")
    _common(cache)
    cache.add_argument("--out", help="cache folder (default: next to the store)")
    cache.set_defaults(func=run_cache)
