"""Model-backend plumbing shared by the ``caption`` and ``triples`` stages.

* :mod:`.openai_client`: an OpenAI-compatible chat-completions client
  (vLLM, SGLang, Ollama, LM Studio, ...), stdlib HTTP, thread-pool
  concurrency, timeouts and retries with backoff.
* :mod:`.hf`: loading Hugging Face models from a hub id or a local folder
  with clear errors, device/dtype resolution, batched greedy generation.
* :mod:`.resumable`: deduplicated, sharded, crash-resumable work over the
  rows of an entry (through the stage's shard journal).

Nothing here imports torch or transformers at module level.
"""
