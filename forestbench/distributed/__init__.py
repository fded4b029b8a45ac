"""Scale-out of `forestbench run` and `forestbench vo bench` over a Ray cluster (docs/distributed.md).

``shards`` (units of work and the merge of their files) and ``tasks`` (what a worker runs) are
plain Python; ``engine`` and ``vo_bench`` import ray, and only when ``--engine ray`` is used
(``tasks.node_id`` imports it inside a task to read its node id, "" where ray is not installed).
"""
