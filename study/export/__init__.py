"""Deployment files of adapted policies: the target robot's actor as one ONNX graph (``study.export.onnx``)."""
