"""The MLLM layer of PnF: questions -> prompts -> backends -> parsed answers -> multi-hots.

vocab (the question set, groups, multi-hot layout) · prompts · parse · encode · manifest
(what a sidecar folder was made with) · backends/ (simulated, replay, gemini, openai) ·
retry · cache · batch_api · annotate (the precompute behind tools/annotate.py) · config.
"""
