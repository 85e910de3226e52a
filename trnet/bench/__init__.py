"""Benchmarks and their synthetic inputs (``trnet bench``). Nothing in the library imports this
package: the tube mask, the head and the cache (:mod:`~trnet.bench.suite`), the deployment
latency table (:mod:`~trnet.bench.latency`), neighbourhood sizes (:mod:`~trnet.bench.neighbours`),
HiVT inference and training (:mod:`~trnet.bench.hivt`, :mod:`~trnet.bench.hivt_train`), the
synthetic scenes (:mod:`~trnet.bench.synthetic`) and the one timer (:mod:`~trnet.bench.timing`)."""
