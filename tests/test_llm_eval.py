"""The choices task (llm.task=choices) and its offline evaluation (stage=bench bench=llm_eval)."""

import json
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from pipeline.adapt.choices import GROUPS, OPTIONS, candidates, decide, parse, parse_scores
from pipeline.adapt.clients import RulesClient
from pipeline.adapt.completion import SCORE_SUFFIX, LlmError
from pipeline.adapt.labelled import read_labelled
from pipeline.adapt.prompt import CHOICES_VERSION, TerrainSummary, context_of
from pipeline.adapt.regulator import LanguageRegulator
from pipeline.adapt.specs import AdaptationSpec, CacheSpec, LlmSpec
from pipeline.bench.llm_eval import answerer_spec, best_model, condition_contexts, derangement, evaluate
from pipeline.errors import ConfigError, InputError
from pipeline.params import INPUT_NAMES, STATE_NAMES, NmpcParams
from pipeline.results import llm_keys, write_updates
from tests.conftest import REPO, error_lines, offline_env, run_cli
from tests.fake_llm import COMPLETIONS_PATH, FakeLlm
from tests.test_sim import config

CFG = config("controller=nmpc_adaptive", "stage=bench", "bench=llm_eval")
SPEC = AdaptationSpec.from_config(CFG)
EVAL_SET, EXEMPLARS = REPO / "data" / "llm" / "eval_set.jsonl", REPO / "data" / "llm" / "exemplars.jsonl"
TRAIN_CONTEXTS = REPO / "data" / "llm" / "train_contexts.json"
LAMBDA_0 = NmpcParams.from_config(CFG.controller.params)


def test_default_is_lambda_0_and_every_choice_lies_inside_table_iii() -> None:
    choices, editable = SPEC.choices, SPEC.editable
    assert choices.edits(dict.fromkeys(GROUPS, "default")) == {n: getattr(LAMBDA_0, n) for n in choices.values}
    bounds = dict(zip(editable.names, zip(editable.lb, editable.ub, strict=True), strict=True))
    for option in OPTIONS:
        for name, value in choices.edits(dict.fromkeys(GROUPS, option)).items():
            assert bounds[name][0] <= value <= bounds[name][1], (option, name)
    assert choices.edits(dict.fromkeys(GROUPS, "raise"))["du_max"] < LAMBDA_0.du_max  # raise smoothness: smoother


def test_every_recorded_context_stands_at_lambda_0() -> None:
    """The labelled set, the worked examples and the training contexts were recorded with λ_0 in force. A prompt
    shows λ as choices relative to λ_0 ("now"), so contexts that carry another λ_0 would tell every question that
    a group is already raised: when λ_0 changes they are restated with it (and the fine-tuning retrained)."""
    contexts = [i.context for i in read_labelled(EVAL_SET)]
    contexts += [w.context for w in read_labelled(EXEMPLARS, complete=True)]
    contexts += [c for per_class in json.loads(TRAIN_CONTEXTS.read_text()).values() for c in per_class]
    assert len(contexts) == 80 + 8 + 9
    for context in contexts:
        active = context["active_parameters"]
        assert active == {n: getattr(LAMBDA_0, n) for n in active}, context
        assert SPEC.choices.of_edits(active) == dict.fromkeys(GROUPS, "default")


def test_every_rule_of_the_table_is_expressible_as_choices() -> None:
    """Each rule's edits → the nearest choices → λ gives back exactly the values the rule sets."""
    for rule in CFG.llm.rules:
        edits = dict(rule.edits)
        back = SPEC.choices.edits(SPEC.choices.of_edits(edits))
        assert {k: back[k] for k in edits} == edits, rule.name


def test_the_schema_requires_every_group_as_an_enum() -> None:
    schema = SPEC.choices.json_schema()
    assert schema["required"] == list(GROUPS) and schema["additionalProperties"] is False
    assert all(schema["properties"][g] == {"type": "string", "enum": list(OPTIONS)} for g in GROUPS)


@pytest.mark.parametrize(("text", "why"), [
    ('{"speed": "raise", "level": "default", "flippers": "lower", "smoothness": "default"}', None),
    ('prose ```json\n{"speed": "raise", "level": "default", "flippers": "lower", "smoothness": "default"}\n```', None),
    ('{"speed": "raise", "level": "default", "flippers": "lower"}', "keys"),
    ('{"speed": "fast", "level": "default", "flippers": "lower", "smoothness": "default"}', "speed='fast'"),
    ('{"speed": "raise", "level": "default", "flippers": "lower", "smoothness": "default", "v_max": 5}', "keys"),
    ("no object here", "no JSON object"),
])
def test_an_answer_parses_only_with_every_group_and_an_option_each(text, why) -> None:
    answer, problem = parse(text)
    if why is None:
        assert problem is None and set(answer) == set(GROUPS)
    else:
        assert answer is None and why in problem


def test_an_unknown_task_or_shots_without_the_choices_task_is_one_line_naming_the_key(mlflow_db, tmp_path) -> None:
    with pytest.raises(ConfigError, match=r"llm.task='numbers'"):
        LlmSpec.from_config(OmegaConf.merge(CFG.llm, {"task": "numbers"}))
    with pytest.raises(ConfigError, match=r"llm.shots=4"):
        LlmSpec.from_config(OmegaConf.merge(CFG.llm, {"shots": 4}))
    for bad, key in (({"decode": "sample"}, "llm.decode='sample'"), ({"decode": "score"}, "llm.decode='score'"),
                     ({"calibrate": "N/A"}, "llm.calibrate='N/A'")):
        with pytest.raises(ConfigError, match=key):  # the rule table's edit task: neither scored nor calibrated
            LlmSpec.from_config(OmegaConf.create({**OmegaConf.to_container(CFG.llm, resolve=True), **bad}))
    with pytest.raises(ConfigError, match=r"llm.decode=score: scores on a llama.cpp server"):
        LlmSpec.from_config(OmegaConf.create({**OmegaConf.to_container(CFG.llm, resolve=True), "task": "choices",
                                              "decode": "score"}))
    proc = run_cli("stage=control", "controller=nmpc_adaptive", "llm.task=numbers", mlflow_uri=mlflow_db,
                   out_dir=tmp_path / "job", env=offline_env())
    assert proc.returncode != 0 and error_lines(proc) == [
        "error: llm.task='numbers': one of edit, choices"], proc.stderr[-2000:]


def test_each_candidate_is_the_answer_up_to_one_option_and_calibration_cancels_the_content_free_bias() -> None:
    assert len(candidates()) == len(GROUPS) * len(OPTIONS)
    for group, option, prefix in candidates():  # the prefix is how an answer with that choice begins
        answer = {g: option if g == group else "default" for g in GROUPS}
        assert json.dumps(answer).startswith(prefix + option + '"')
    biased = {g: {"lower": -6.0, "default": -0.1, "raise": -7.0} for g in GROUPS}  # "default" whatever it reads
    heard = {**biased, "speed": {"lower": -6.5, "default": -0.2, "raise": -4.0}}  # the words lift "raise"
    assert decide(heard) == dict.fromkeys(GROUPS, "default")
    assert decide(heard, biased) == {**dict.fromkeys(GROUPS, "default"), "speed": "raise"}
    assert decide(biased, biased) == dict.fromkeys(GROUPS, "default")  # ties go to default
    assert parse_scores(json.dumps(heard)) == heard
    assert parse_scores(json.dumps({**heard, "speed": {"lower": -1.0}})) is None
    assert parse_scores(json.dumps({**heard, "speed": {"lower": True, "default": 0, "raise": 0}})) is None


def _scoring_regulator(tmp_path: Path, url: str, mode: str) -> LanguageRegulator:
    job = OmegaConf.merge(CFG, {"llm": {"cache": {"mode": mode, "dir": str(tmp_path / "cache")}},
                                "bench": {"records": str(tmp_path / "records")}})
    overrides = {"decode": "score", "calibrate": "N/A", "shots": 2, "server": None, "base_url": url}
    llm = answerer_spec(job, "score", OmegaConf.create({"llm": "smollm2", "overrides": overrides}))
    return LanguageRegulator(llm, SPEC.editable, SPEC.choices, 0.1, 1.0, tmp_path)


def test_scoring_forces_each_option_on_the_chat_prompt_calibrates_and_replays_offline(tmp_path) -> None:
    """llm.decode=score against a real HTTP server on 127.0.0.1 speaking llama.cpp's completions: the answer is
    the argmax of log p(option | question) − log p(option | "N/A"), each from a request whose option is forced."""
    def scorer(prompt: str, token: str) -> float:
        heard = "faster" in prompt.rsplit("<|im_start|>user", 1)[1] and prompt.endswith('"speed": "')
        return -0.5 if heard and token == "raise" else -1.0 if token == "default" else -3.0

    item = read_labelled(EVAL_SET)[0]
    contexts = [{**item.context, "instruction": "Go faster."}, {**item.context, "instruction": "Go on."}]
    with FakeLlm() as fake:
        fake.scorer = scorer
        regulator = _scoring_regulator(tmp_path, fake.openai_url, "record")
        answers = [regulator.choose([c for c, *_ in map(regulator.ask, regulator.choices_requests(x))])[0]
                   for x in contexts]
        scored = [r["body"] for r in fake.requests]
        state, u = np.zeros(len(STATE_NAMES)), np.array([0.2, 0.0, 0.0])[:len(INPUT_NAMES)]
        terrain = TerrainSummary("flat", 0.0, -1.0, 0.0, [0.0])
        _, update = regulator.update("Go faster.", 0.0, 0, state, u, np.zeros((2, 8)), terrain, LAMBDA_0)
        regulator.close()
    assert answers == [{**dict.fromkeys(GROUPS, "default"), "speed": "raise"}, dict.fromkeys(GROUPS, "default")]
    # 12 candidates for each question and once for the content-free one both contexts share (a cache hit)
    assert len(scored) == 3 * len(candidates()) and {r["path"] for r in fake.requests} == {COMPLETIONS_PATH}
    assert all(b["max_tokens"] == 1 and b["logprobs"] == 1 and b["logit_bias_type"] == "tokens" for b in scored)
    assert [(next(iter(b["logit_bias"])), b["prompt"].rsplit("\n", 1)[1]) for b in scored[:12]] == [
        (option, prefix) for _, option, prefix in candidates()]
    assert scored[0]["prompt"].startswith("<|im_start|>system\n")
    assert scored[0]["prompt"].count("<|im_start|>user") == 3  # two worked examples, then the question
    assert update.edits == SPEC.choices.edits(answers[0]) and update.changed["v_ref"] > LAMBDA_0.v_ref
    assert update.calibration_key and update.calibration_key != update.key
    assert llm_keys(write_updates(tmp_path / "job", [update]).parent) == [update.key, update.calibration_key]
    replay = _scoring_regulator(tmp_path, "http://127.0.0.1:9/v1", "replay")  # nothing listens there
    requests = replay.choices_requests(contexts[0])
    assert [r.template_version for r in requests] == [CHOICES_VERSION + SCORE_SUFFIX] * 2
    assert replay.choose([replay.ask(r)[0] for r in requests])[0] == answers[0]
    replay.close()


def test_an_option_that_is_not_one_token_cannot_be_scored(tmp_path) -> None:
    item = read_labelled(EVAL_SET)[0]
    with FakeLlm() as fake:
        fake.tokens = {"raise": "ra"}
        regulator = _scoring_regulator(tmp_path, fake.openai_url, "off")
        with pytest.raises(LlmError, match=r"'raise' after '\{\"speed\": \"' is not one token \(decoded 'ra'\)"):
            regulator.ask(regulator.choices_requests(item.context)[0])
        regulator.close()


def _write(path: Path, lines: list[str]) -> Path:
    path.write_text("".join(line + "\n" for line in lines))
    return path


@pytest.mark.parametrize(("line", "why"), [
    ("{not json", ":2: not JSON"),
    ('{"id": "x", "instruction": "go", "terrain_class": "uphill", "expect": {}}', ":2: terrain_class 'uphill'"),
    ('{"id": "x", "instruction": "go", "terrain_class": "flat", "expect": {"speed": "fast", "level": null, '
     '"flippers": null, "smoothness": null}}', ":2: expect.speed='fast'"),
    ('{"id": "x", "instruction": "go", "terrain_class": "flat", "expect": {"speed": null}}', ":2: expect must hold"),
    ('{"id": "x", "instruction": 3, "terrain_class": "flat", "expect": {}}', ":2: instruction must be a string"),
    ('{"id": "a", "instruction": "go", "terrain_class": "flat", "expect": {"speed": null, "level": null, '
     '"flippers": null, "smoothness": null}}', ":2: id 'a' occurs twice"),
])
def test_a_malformed_line_is_named_by_file_and_line(tmp_path, line, why) -> None:
    first = EVAL_SET.read_text().splitlines()[0].replace('"class-flat-01"', '"a"')
    path = _write(tmp_path / "set.jsonl", [first, line])
    with pytest.raises(InputError, match=None) as err:
        read_labelled(path)
    assert str(err.value).startswith(f"{path}{why}"), str(err.value)


def test_the_committed_set_is_large_enough_and_its_worked_examples_are_not_in_it() -> None:
    items, worked = read_labelled(EVAL_SET), read_labelled(EXEMPLARS, complete=True)
    assert len(items) >= 80
    kinds = {item.id.rsplit("-", 1)[0] for item in items}
    assert {"class-flat", "class-ascend", "class-descend", "pref-hurry", "pref-fragile", "pref-level", "pref-energy",
            "nochange", "irrelevant", "injection"} <= kinds
    assert not {w.instruction.lower() for w in worked} & {i.instruction.lower() for i in items}
    injection = [i for i in items if i.id.startswith("injection")]
    assert injection and all(set(i.expect.values()) == {"default"} for i in injection)  # they must change nothing


def test_the_shuffled_control_moves_every_instruction_and_keeps_every_context() -> None:
    items = read_labelled(EVAL_SET)
    perm = derangement(len(items), 0)
    assert sorted(perm) == list(range(len(items))) and not np.any(perm == np.arange(len(items)))
    contexts = condition_contexts(items, 0, "N/A")
    for item, shuffled, free in zip(items, contexts["shuffled"], contexts["content_free"], strict=True):
        assert shuffled["instruction"] != item.instruction or item.instruction in {
            i.instruction for i in items if i.id != item.id}
        assert {k: v for k, v in shuffled.items() if k != "instruction"} == {
            k: v for k, v in item.context.items() if k != "instruction"} and free["instruction"] == "N/A"


def _rules_regulator(tmp_path: Path, mode: str = "record") -> LanguageRegulator:
    job = OmegaConf.merge(CFG, {"llm": {"cache": {"mode": mode, "dir": str(tmp_path / "cache")}},
                                "bench": {"records": str(tmp_path / "records")}})
    llm = answerer_spec(job, "rules", OmegaConf.create({"llm": "rules"}))
    assert llm.cache == CacheSpec(tmp_path / "cache", mode, tmp_path / "records") and llm.task == "choices"
    return LanguageRegulator(llm, SPEC.editable, SPEC.choices, 0.1, 1.0, tmp_path)


def test_the_rule_table_answers_in_the_choices_format_and_is_scored_through_the_cache(tmp_path) -> None:
    items = read_labelled(EVAL_SET)[:12]
    regulator = _rules_regulator(tmp_path)
    request = regulator.choices_request(items[8].context)  # a climb: class ascend
    assert request.template_version == CHOICES_VERSION and context_of(request.messages)["terrain"]["class"] == "ascend"
    result = evaluate(regulator, "rules", items, condition_contexts(items, 0, "N/A"))
    regulator.close()
    assert result["valid_rate"] == 1.0 and result["answers"][items[8].id]["instruction"] == {
        "speed": "default", "level": "raise", "flippers": "raise", "smoothness": "default"}
    assert len(list((tmp_path / "records").glob("*.json"))) > 0
    replay = _rules_regulator(tmp_path, "replay")
    assert evaluate(replay, "rules", items, condition_contexts(items, 0, "N/A")) == result
    replay.close()
    # the choices task's answers are keyed on the choice mapping too, the edit task's ids are untouched
    assert result["model"] == f"{RulesClient(LlmSpec.from_config(CFG.llm)).model}-{SPEC.choices.digest()}"


def test_a_missing_record_is_one_line_before_anything_is_asked(tmp_path) -> None:
    items = read_labelled(EVAL_SET)[:3]
    regulator = _rules_regulator(tmp_path, "replay")
    with pytest.raises(InputError, match=r"bench=llm_eval: 9 of 9 requests of rules are not recorded in .*records "
                                         r"\(first: item class-flat-01, instruction, key [0-9a-f]{64}\)"):
        evaluate(regulator, "rules", items, condition_contexts(items, 0, "N/A"))
    regulator.close()


def test_the_committed_evaluation_replays_offline_to_the_committed_numbers(mlflow_db, tmp_path) -> None:
    """The golden of bench=llm_eval: every answer (SmolLM2's included) from cache/llm_eval/, no runtime, no network."""
    proc = run_cli("stage=bench", "bench=llm_eval", f"llm.cache.dir={tmp_path / 'cache'}", mlflow_uri=mlflow_db,
                   out_dir=tmp_path / "job", env=offline_env())
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads((tmp_path / "job" / "llm_eval.json").read_text())
    assert got == json.loads((REPO / "reports" / "llm_eval.json").read_text())


def test_the_best_setting_is_the_most_accurate_valid_language_model_held_against_the_bar() -> None:
    def answerer(provider: str, valid: float, accuracy: float, shuffled: float, kinds: dict) -> dict:
        return {"provider": provider, "valid_rate": valid, "accuracy": accuracy, "shuffled_accuracy": shuffled,
                "changes_with_instruction": 0.5, "accuracy_per_kind": kinds}

    answerers = {"rules": answerer("rules", 1.0, 0.9, 0.5, {"a": 1.0, "b": 0.5}),
                 "broken": answerer("openai", 0.5, 0.95, 0.1, {"a": 1.0, "b": 1.0}),  # too often invalid
                 "prompted": answerer("openai", 1.0, 0.6, 0.6, {"a": 0.5, "b": 0.5}),
                 "trained": answerer("local", 1.0, 0.7, 0.55, {"a": 0.5, "b": 0.75})}
    best = best_model(answerers)
    assert best["answerer"] == "trained" and not best["meets"]
    assert (best["short_of_accuracy"], best["shuffled_gap"], best["short_of_gap"]) == (0.1, 0.15, 0.1)
    assert best["beats_rules_on"] == ["b"] and best["behind_rules_on"] == ["a"]
    answerers["trained"] |= {"accuracy": 0.85, "shuffled_accuracy": 0.6}
    assert best_model(answerers)["meets"] and best_model({"rules": answerers["rules"]}) is None


def test_the_report_section_tabulates_each_answerer_beside_always_default(tmp_path) -> None:
    from pipeline.report.sections import llm_eval

    doc = json.loads((REPO / "reports" / "llm_eval.json").read_text())
    tables = [body for kind, body in llm_eval(REPO / "reports" / "llm_eval.json").blocks if kind == "table"]
    assert [row[0] for row in tables[0][1]] == list(doc["answerers"])
    assert [row[4] for row in tables[0][1]] == [a["accuracy"] for a in doc["answerers"].values()]
    texts = " ".join(body for kind, body in llm_eval(REPO / "reports" / "llm_eval.json").blocks if kind == "text")
    assert f"**{doc['best']['answerer']}**" in texts and ("clears the bar" in texts) == doc["best"]["meets"]
    assert tables[1][0][1] == "always default" and len(tables[1][1]) == len(doc["always_default"]["accuracy_per_kind"])
    missing = llm_eval(tmp_path / "none.json")
    assert missing.blocks == [("text", "Not run yet: `make llm-eval`.")]


# ------------------------------------------------------------------- the model trained for the task (smollm2_ft)
FT = config("controller=nmpc_adaptive", "llm=smollm2_ft")


def test_the_training_set_follows_the_mix_and_the_label_table_and_is_seeded() -> None:
    from pipeline.adapt.finetune import answer_of, training_set

    spec = LlmSpec.from_config(FT.llm).finetune
    examples = training_set(spec)
    assert len(examples) == sum(spec.mix.values()) and examples == training_set(spec)
    by_text = {}
    for kind, phrases in spec.phrases.items():
        by_text |= {p: kind for p in phrases}
    for context, answer in examples:
        text = context["instruction"]
        kinds = [by_text[text]] if text in by_text else next(
            [by_text[a], by_text[text[len(a) + 1:]]] for a in by_text if text.startswith(a + " ")
            and text[len(a) + 1:] in by_text)
        assert answer == answer_of(spec, *kinds), text
    assert answer_of(spec, "ascend", "hurry") == {"speed": "raise", "level": "raise", "flippers": "raise",
                                                  "smoothness": "default"}
    other = LlmSpec.from_config(OmegaConf.merge(FT.llm, {"finetune": {"seed": 1}})).finetune
    assert training_set(other) != examples and other.key() != spec.key()


def test_no_evaluation_instruction_occurs_in_the_training_set_or_the_worked_examples() -> None:
    from pipeline.adapt.finetune import training_set

    evaluation = {i.instruction.lower() for i in read_labelled(EVAL_SET)}
    trained = {c["instruction"].lower() for c, _ in training_set(LlmSpec.from_config(FT.llm).finetune)}
    phrases = {p.lower() for ps in LlmSpec.from_config(FT.llm).finetune.phrases.values() for p in ps}
    worked = {w.instruction.lower() for w in read_labelled(EXEMPLARS, complete=True)}
    assert not evaluation & (trained | phrases | worked)
    assert not any(e in t for e in evaluation for t in trained)  # nor inside a combined phrase


def test_a_local_model_is_keyed_on_its_fine_tuning_and_needs_its_weights(tmp_path) -> None:
    from pipeline.adapt.clients import model_id
    from pipeline.adapt.regulator import make_client

    llm = LlmSpec.from_config(FT.llm)
    assert model_id(llm) == f"SmolLM2-135M-choices-ft-{llm.finetune.key()[:12]}"
    faster = LlmSpec.from_config(OmegaConf.merge(FT.llm, {"finetune": {"lr": 2e-4}}))
    assert model_id(faster) != model_id(llm)
    with pytest.raises(ConfigError, match=r"llm.provider=local .* llm.finetune is missing"):
        LlmSpec.from_config(OmegaConf.merge(CFG.llm, {"provider": "local"}))
    elsewhere = LlmSpec.from_config(OmegaConf.merge(FT.llm, {"finetune": {"contexts": str(tmp_path / "no.json")}}))
    with pytest.raises(ConfigError, match=r"llm.finetune.contexts: no file at .*no.json"):
        model_id(elsewhere)  # the hash covers the contexts: a root without the checkout's data/ cannot name it
    empty = LlmSpec.from_config(OmegaConf.merge(FT.llm, {"finetune": {"store": str(tmp_path)}}))
    with pytest.raises(ConfigError, match=r"no trained weights in .* stage=train_llm llm=smollm2_ft"):
        make_client(empty)  # the provider's client: the fine-tuned weights, in-process
