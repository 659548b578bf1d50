"""Speed and scale measurements; each prints ratios against a baseline run in the same process.

``python -m benchmarks`` runs the ``bench_*`` modules. Against another git revision, in one
process and interleaved: ``python -m benchmarks.fit_ab`` (the solver's fit), ``.ab_flags``
(the small-frame flags) and ``.bridge_ab REV [SECONDS]`` (the whole bridge in real time, thread
CPU per frame, notification and link read, and the loop's share of a core).
"""
