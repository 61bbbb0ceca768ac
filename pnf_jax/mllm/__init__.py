"""The MLLM layer of PnF: questions -> prompts -> backends -> parsed answers -> multi-hots.

vocab (the question set, groups, multi-hot layout) · prompts · parse · encode · sidecar
(the files the input pipeline zips in) · backends/ (simulated, replay, gemini, openai) ·
retry · cache · batch_api · annotate (the precompute behind tools/annotate.py) · config.
"""
