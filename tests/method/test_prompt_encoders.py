"""Prompt encoders: the table with a null or a separate unknown row, and the
hashed n-gram encoder that embeds every instruction, a new one included."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pydantic
import pytest
import torch

from geco.config import EncoderConfig, GeCOConfig, MLPConfig, replace
from geco.data import EpisodeDataset
from geco.encoders import NULL_PROMPT, UNKNOWN_ROW_KEY, to_separate_unknown
from geco.model import GeCOModel
from geco.observation import ObservationPreparer
from geco.policy import GeCOPolicy, PolicyRequest
from geco.prompts import normalize_prompt, prompt_ngram_ids, prompt_ngrams
from geco.recipe import config_for_dataset
from geco.toy import PROMPT_KEY, STATE_KEY, label_state, make_toy_dataset
from geco.training import TrainConfig, Trainer

ROOT = Path(__file__).resolve().parents[2]
BUNDLED = ROOT / "models" / "geco-metaworld-mt10"
NEW_FIELDS = ("prompt_encoder", "unknown_prompt", "hash_buckets", "prompt_max_ngrams")
PROMPTS = (
    "reach the goal position",
    "push the puck to the goal",
    "open the drawer",
    "close the drawer",
    "slide the window open",
    "slide the window closed",
    "go to target 1",
    "go to target 2",
)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = make_toy_dataset(
        tmp_path_factory.mktemp("prompts") / "data", episodes_per_label=2, with_prompt=True
    )
    return EpisodeDataset(path)


def _config(dataset, **encoder):
    return config_for_dataset(
        dataset,
        network=MLPConfig(hidden_dim=16, depth=1),
        encoder=EncoderConfig(embed_dim=8, **encoder),
        horizon=2,
        steps_per_call=1,
    )


def _preparer(cfg: GeCOConfig, policy: GeCOPolicy) -> ObservationPreparer:
    return ObservationPreparer(cfg.observation, policy.normalizer, cfg.encoder)


def _obs(prompt: str) -> dict:
    return {STATE_KEY: label_state(0, 3), PROMPT_KEY: prompt}


# --- hashing ----------------------------------------------------------------------------------


def test_hashing_is_the_same_in_another_process():
    code = (
        "import json; from geco.prompts import prompt_ngram_ids as f; "
        f"print(json.dumps([f(p, 4096, 64).tolist() for p in {list(PROMPTS)!r}]))"
    )
    env = {**os.environ, "PYTHONHASHSEED": "12345"}  # another salt for str hash()
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    )
    here = [prompt_ngram_ids(p, 4096, 64).tolist() for p in PROMPTS]
    assert json.loads(out.stdout) == here


def test_different_instructions_get_different_ngram_sets():
    sets = [frozenset(prompt_ngram_ids(p, 4096, 256).tolist()) - {0} for p in PROMPTS]
    assert len(set(sets)) == len(PROMPTS)
    assert all(sets)


def test_text_is_normalised_and_ngrams_are_words_bigrams_and_trigrams():
    assert normalize_prompt("  Open  The\tDoor ") == "open the door"
    assert np.array_equal(
        prompt_ngram_ids("  Open  The\tDoor ", 4096, 64),
        prompt_ngram_ids("open the door", 4096, 64),
    )
    assert prompt_ngrams("Ab c") == ["w:ab", "w:c", "b:ab c", "c: ab", "c:ab ", "c:b c", "c: c "]
    assert prompt_ngrams("   ") == []
    ids = prompt_ngram_ids("open the door", 16, 4)  # cut at the width, ids in 1 … buckets
    assert ids.shape == (4,) and ((ids >= 1) & (ids <= 16)).all()
    assert (prompt_ngram_ids("a", 16, 8)[2:] == 0).all()  # padded with 0


# --- config -----------------------------------------------------------------------------------


def test_old_configs_load_with_todays_defaults():
    raw = json.loads((BUNDLED / "config.json").read_text())
    # A config.json written before these fields existed.
    raw["encoder"] = {k: v for k, v in raw["encoder"].items() if k not in NEW_FIELDS}
    cfg = GeCOConfig.model_validate(raw)
    assert cfg.encoder.prompt_encoder == "table" and cfg.encoder.unknown_prompt == "null"
    assert cfg.encoder == EncoderConfig(**raw["encoder"])
    with pytest.raises(pydantic.ValidationError, match="needs prompt_encoder 'table'"):
        EncoderConfig(prompt_encoder="hashed", unknown_prompt="separate")


def test_the_default_table_encoder_has_todays_tensors(dataset):
    keys = {k for k in GeCOModel(_config(dataset)).state_dict() if "prompt" in k}
    assert keys == {"encoder.prompt.embedding.weight"}


# --- hashed -----------------------------------------------------------------------------------


def test_hashed_encoder_embeds_an_unknown_prompt_apart_from_null(dataset, tmp_path):
    cfg = _config(dataset, prompt_encoder="hashed")
    Trainer(cfg, TrainConfig(steps=2, batch_size=8, progress=False), dataset, tmp_path).run()
    policy = GeCOPolicy.from_checkpoint(tmp_path)
    preparer = _preparer(cfg, policy)
    batch = preparer.prepare([_obs("go to target 1"), _obs("do a backflip"), _obs("  ")])
    assert batch[PROMPT_KEY].shape == (3, cfg.encoder.prompt_max_ngrams)
    tokens = policy.encode_prepared(batch)[:, -1]  # the prompt token (+ its feature embedding)
    null = policy.encode_prepared({STATE_KEY: batch[STATE_KEY][:1], PROMPT_KEY: torch.tensor([0])})
    assert torch.equal(tokens[2], null[0, -1])  # no n-grams: the null vector
    assert not torch.allclose(tokens[1], null[0, -1])  # unknown: its own, not null
    assert not torch.allclose(tokens[1], tokens[0])
    # The training path (prompt indices through the n-gram table) gives the inference token.
    known = preparer.prompt_id("go to target 1")
    by_index = {STATE_KEY: batch[STATE_KEY][:1], PROMPT_KEY: torch.tensor([known])}
    assert torch.allclose(policy.encode_prepared(by_index)[0, -1], tokens[0], atol=1e-6)
    requests = [PolicyRequest(_obs("do a backflip"), seed=0, max_steps=2)]
    policy.preparer = preparer
    assert policy.infer(requests)[0].actions.shape == (2, 2)


# --- separate unknown row ---------------------------------------------------------------------


def test_separate_maps_unknown_prompts_to_a_row_training_never_touches(dataset, tmp_path):
    cfg = _config(dataset, unknown_prompt="separate")
    train = TrainConfig(steps=1, batch_size=8, weight_decay=0.5, progress=False)
    trainer = Trainer(cfg, train, dataset, tmp_path)
    before = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    trainer.run()
    after = trainer.model.state_dict()
    assert torch.equal(after[UNKNOWN_ROW_KEY], before[UNKNOWN_ROW_KEY])
    assert torch.equal(trainer.ema[UNKNOWN_ROW_KEY], before[UNKNOWN_ROW_KEY])
    key = "encoder.prompt.embedding.weight"
    assert not torch.equal(after[key], before[key])  # the rest did train
    policy = GeCOPolicy.from_checkpoint(tmp_path)
    preparer = _preparer(cfg, policy)
    unknown = len(cfg.observation.prompts) + 1
    assert preparer.prompt_id("do a backflip") == unknown
    assert preparer.prompt_id("go to target 1") == 2
    prepared = preparer.prepare([_obs("do a backflip"), _obs("go to target 0")])
    assert prepared[PROMPT_KEY].tolist() == [unknown, 1]
    row = policy.model.encoder.prompt(torch.tensor([unknown]))
    assert torch.equal(row, before[UNKNOWN_ROW_KEY])
    # Without the encoder config the preparer keeps today's mapping (unknown → null).
    assert ObservationPreparer(cfg.observation, policy.normalizer).prompt_id("x") == NULL_PROMPT


def _null_version(policy: GeCOPolicy) -> GeCOPolicy:
    """The bundled weights as they were before the unknown row: unknown prompts on null."""
    cfg = replace(policy.cfg, encoder={"unknown_prompt": "null"})
    state = {k: v for k, v in policy.model.state_dict().items() if k != UNKNOWN_ROW_KEY}
    model = GeCOModel(cfg)
    model.load_state_dict(state)
    return GeCOPolicy(cfg, model.eval())


def test_converted_bundled_checkpoint_acts_identically_on_known_prompts():
    shipped = GeCOPolicy.from_checkpoint(BUNDLED)
    assert shipped.cfg.encoder.unknown_prompt == "separate"  # chosen in OOD.md
    original = _null_version(shipped)
    cfg, state = to_separate_unknown(original.cfg, dict(original.model.state_dict()))
    # The shipped row is the converter's (a fixed seed): the conversion is reproducible.
    assert torch.equal(state[UNKNOWN_ROW_KEY], shipped.model.state_dict()[UNKNOWN_ROW_KEY])
    assert cfg.encoder.unknown_prompt == "separate"
    assert state[UNKNOWN_ROW_KEY].shape == (1, cfg.encoder.embed_dim)
    model = GeCOModel(cfg)
    model.load_state_dict(state)
    converted = GeCOPolicy(cfg, model.eval())
    converted.preparer = _preparer(cfg, converted)
    state_key = cfg.observation.features[0].key
    rng = np.random.default_rng(0)
    prompts = [*cfg.observation.prompts, "do a backflip"]
    observations = [
        {state_key: rng.normal(size=39).astype(np.float32), "prompt": p} for p in prompts
    ]
    requests = [PolicyRequest(o, seed=i, max_steps=3) for i, o in enumerate(observations)]
    before = [out.actions for out in original.infer(requests)]
    after = [out.actions for out in converted.infer(requests)]
    for a, b in zip(before[:-1], after[:-1], strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(before[-1], after[-1])  # the unknown prompt: its own row now
    with pytest.raises(ValueError, match="only a table encoder"):
        to_separate_unknown(cfg, state)
