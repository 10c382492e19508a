"""The applications: one module per ``patchalign`` sub-command, above the library.

=================  =======================================================================
module             command
=================  =======================================================================
:mod:`.collect`    ``patchalign collect metaworld | calvin``: scripted-expert demos
:mod:`.convert`    ``patchalign convert rlbench-packaged | rlbench-raw | calvin``
:mod:`.train`      ``patchalign train``, ``patchalign cache-features``
:mod:`.evaluate`   ``patchalign eval``: Meta-World, RLBench, CALVIN, the closed-loop ceiling
:mod:`.ablate`     ``patchalign ablate``: every fusion variant on the same data (Table III)
:mod:`.curve`      ``patchalign curve``: success against training step
:mod:`.failures`   ``patchalign failures``: where failed Meta-World episodes ended, per task
:mod:`.viz`        ``patchalign viz``: patches, regions, attention
:mod:`.bench`      ``patchalign bench``: what a step, a prediction, the point ops cost
:mod:`.demo`       ``patchalign demo``: the CPU demo (collect, train two variants, evaluate)
=================  =======================================================================

Each registers its sub-command with ``register(subparsers)`` (wired in :mod:`patchalign.cli`)
and keeps heavy imports inside the functions it runs, so ``patchalign --help`` stays fast.
The library below (configuration, geometry, encoders, fusion, policy, data, train,
benchmarks) never imports this package.
"""
