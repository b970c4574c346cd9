"""model: a small PaLI-style vision-language-action model in JAX that writes actions as text.

tokenizer.py   word vocabulary + one token per answer integer + character fallback (JSON)
vla.py         VLAConfig, presets tiny/small/base, the network, the prefix-LM mask, FLOP count
decode.py      KV-cached batched greedy decoding and the action-grammar constraint
train.py       `langtable train`: co-training loop, metrics, Orbax checkpoints, data parallelism
checkpoint.py  run folders (Orbax) and compact float16 export folders; loading with clear errors
policy.py      load_policy(path): the Policy protocol of docs/INTERFACES.md
bench.py       `langtable bench-model`: examples/s, MFU against a measured matmul ceiling, latency
state_bc.py    `langtable state-bc`: the privileged-state MLP baseline, and the teacher of --distill
widen.py       a checkpoint widened to a larger width that computes the same function
"""
