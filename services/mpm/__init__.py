"""The motion prediction module (MPM): an MLLM that reads the camera image and the task and
answers one of the 37 motion instructions. Data builder, training, evaluation and server."""
