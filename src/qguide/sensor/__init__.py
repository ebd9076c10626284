"""The sensor path: the :class:`~qguide.sensor.sampler.Sampler` (RGB -> pattern -> samples -> dense depth),
the model spec and the shipped models, the self-check, closed-loop simulation, ONNX export and backend.
"""
