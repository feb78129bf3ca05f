"""The models: PIRLNav's IL policy (il_policy, resnet), the NavLLM model and agent (navllm_model,
navllm_agent, llm, obs_encoder, prompt, answers, decoding, targets) and SemExp (semexp)."""
