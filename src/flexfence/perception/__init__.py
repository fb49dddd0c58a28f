"""Camera-side algorithms of the thesis (4.3, 5.1-5.5.3) as pure functions on arrays.

No I/O (except the explicit background save/load), no threads, no globals.
:class:`~flexfence.perception.pipeline.PerceptionPipeline` composes the stages
into one :class:`~flexfence.perception.pipeline.PerceptionResult` per frame.
"""
