"""MLLM backends behind one async interface (`base.Backend`); `create_backend` picks one."""
