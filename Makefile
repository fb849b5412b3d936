# Any2Any study harness. `make install` then `make smoke` on a fresh machine.
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
STUDY   := $(BIN)/python -m study
SCALE   ?= gpu
export JAX_COMPILATION_CACHE_DIR ?= $(CURDIR)/.jax_cache

.PHONY: install test smoke figures bench bench-physics export-robots \
        sweep-sources sweep-scope sweep-transfer sweep-transfer-mlp sweep-scope-mlp sweep-peft-mlp sweep-peft sweep-data sweep-data-mlp sweep-gpu sweep-rank sweep-rank-mlp clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

install: $(BIN)/python
	$(BIN)/python -m pip install -q -e '.[test]'

# Two workers on two cores (at most 4): the tests' cost is single-threaded XLA compilation.
test:
	$(BIN)/python -m pytest -q -n auto --maxprocesses 4 --dist loadgroup

# CPU-scale programs are tiny: compile time dominates, so compile without LLVM optimizations.
CPU_XLA := --xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false

# The smoke figures and their index go to build/smoke (ignored): results/README.md is the index of the
# shipped results (make figures), which a smoke-only index would replace.
smoke:
	XLA_FLAGS="$${XLA_FLAGS:-$(CPU_XLA)}" $(STUDY) sweep run sweeps/smoke.toml --scale cpu
	$(STUDY) figures --sweep smoke --out build/smoke

figures:  # results/ -> the README's Results block; results/gpu (GPU slices) -> its GPU block
	$(STUDY) figures --readme README.md
	$(STUDY) figures --results results/gpu --readme README.md --block gpu
	$(STUDY) bench table --readme README.md --tables train,jobs
	$(STUDY) bench table --readme results/gpu/README.md

bench:
	$(STUDY) bench train

bench-physics:
	$(STUDY) bench physics

export-robots:
	$(STUDY) robots export build/robots

sweep-sources:
	$(STUDY) sweep run sweeps/sources.toml --scale $(SCALE)
sweep-scope:
	$(STUDY) sweep run sweeps/scope.toml --scale $(SCALE)
sweep-transfer:
	$(STUDY) sweep run sweeps/transfer.toml --scale $(SCALE)
sweep-transfer-mlp:  # make sweep-transfer-mlp SCALE=cpu_long: the transfer check on two CPU cores (hours: README Status)
	$(STUDY) sweep run sweeps/transfer_mlp.toml --scale $(SCALE)
sweep-scope-mlp:  # make sweep-scope-mlp SCALE=cpu_long: the scope ablation on two CPU cores (not timed under the paper's task)
	$(STUDY) sweep run sweeps/scope_mlp.toml --scale $(SCALE)
sweep-peft-mlp:  # make sweep-peft-mlp SCALE=cpu_long: the PEFT and alignment ablation on two CPU cores (not timed under the paper's task)
	$(STUDY) sweep run sweeps/peft_mlp.toml --scale $(SCALE)
sweep-peft:
	$(STUDY) sweep run sweeps/peft.toml --scale $(SCALE)
sweep-data:
	$(STUDY) sweep run sweeps/data_fraction.toml --scale $(SCALE)
sweep-data-mlp:  # make sweep-data-mlp SCALE=cpu_long: the data-efficiency study on two CPU cores (not timed under the paper's task)
	$(STUDY) sweep run sweeps/data_fraction_mlp.toml --scale $(SCALE)
sweep-gpu:
	$(STUDY) sweep run sweeps/gpu_budget.toml --scale $(SCALE)
sweep-rank:
	$(STUDY) sweep run sweeps/rank.toml --scale $(SCALE)
sweep-rank-mlp:  # make sweep-rank-mlp SCALE=cpu_long: the LoRA rank study on G1 -> H1 (MLP; not timed)
	$(STUDY) sweep run sweeps/rank_mlp.toml --scale $(SCALE)

clean:
	rm -rf $(VENV) build .jax_cache
