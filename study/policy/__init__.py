"""The policy: actor and critic networks (``nets``) and parameter-efficient fine-tuning on them
(``peft``: LoRA, Adapter, Prefix, injection scopes and trainable masks)."""
