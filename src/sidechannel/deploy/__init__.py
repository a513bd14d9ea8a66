"""Using a trained run: `predict` (a `Predictor` over a run folder's weights, in fp32 or
bf16), `export` (ONNX and TorchScript files that agree with it) and `planner` (a path
planner that asks a collision model where to go).

May import the core (config, runs, normalize, precision, problems); the experiments never
import from here, and nothing here trains."""
