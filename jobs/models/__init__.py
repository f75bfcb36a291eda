"""World models: the nanoGPT-style transformer (`gpt`) and safetensors checkpoints (`checkpoint`)."""
