"""Experiments built on top of training: grids of runs from a spec file (:mod:`.sweep`), tables and learning curves of
groups of runs (:mod:`.report`, :mod:`.plot`), the config-key naming both share (:mod:`.naming`), and the speed and
memory benchmarks (:mod:`.bench` for ``metarelabel bench``, :mod:`.bench_envs` for env steps/s). Nothing is imported
here: import the submodule you need (``from metarelabel.experiments.sweep import run_sweep``), so that importing the
package stays free of torch, matplotlib and Ray.
"""
