"""The GAN trainer's refusals and resumes, and exporting runs as weights: a GAN run is never
trained on a changed or half-trained encoder, and a mistake is one line."""

import dataclasses
import json
import os
import shutil
import signal
from unittest import mock

import jax
import numpy as np
import pytest

from dpcgjax import config as C
from dpcgjax import runs
from dpcgjax.train import ed, gan, loop, trainer


@pytest.fixture(scope="module")
def tiny_gan_run(tmp_path_factory, tiny_ed_run):
    workdir = tmp_path_factory.mktemp("gan-tiny")
    _, cfg = C.preset("tiny")
    with mock.patch.object(gan, "evaluate", wraps=gan.evaluate) as spy:
        summary = gan.train_and_evaluate(dataclasses.replace(cfg, epochs=1), workdir, tiny_ed_run)
    return workdir, summary, [c.kwargs.get("desc", "") for c in spy.call_args_list]


def test_gan_compare_reuses_the_last_validation(tiny_gan_run):
    workdir, summary, descs = tiny_gan_run
    assert "depth dpcg" not in descs and "depth ned" in descs
    last_val = [r for r in loop.read_metrics(workdir / "metrics.jsonl") if r["split"] == "val"][-1]
    assert summary["depth"]["dpcg"]["emd_x10"] == pytest.approx(last_val["emd_x10"])


@pytest.mark.parametrize(
    "change, setting",
    [({"chunk": 16}, "chunk"), ({"feature_loss": "l2"}, "feature_loss"), ({"name": "cpu"}, "name")],
)
def test_gan_rerun_with_other_settings_is_refused_and_the_run_still_loads(
    tiny_gan_run, tiny_ed_run, change, setting
):
    workdir, summary, _ = tiny_gan_run
    files = {p: (workdir / p).read_bytes() for p in ("config.json", "ed.json", "summary.json")}
    _, cfg = C.preset("tiny")
    with pytest.raises(ValueError, match=setting):
        gan.train_and_evaluate(dataclasses.replace(cfg, epochs=1, **change), workdir, tiny_ed_run)
    assert {p: (workdir / p).read_bytes() for p in files} == files
    runs.load_gan(workdir, 128)


def test_gan_refuses_another_encoder_on_resume(tiny_gan_run, tiny_ed_run, tmp_path):
    workdir, _, _ = tiny_gan_run
    other = shutil.copytree(tiny_ed_run, tmp_path / "other-ed")
    _, cfg = C.preset("tiny")
    with pytest.raises(ValueError, match="ed_workdir"):
        gan.train_and_evaluate(dataclasses.replace(cfg, epochs=1), workdir, other)


def test_gan_reads_the_data_root_from_its_ed_run(tiny_ed_run, tiny_root):
    cfg, _ = C.preset("tiny")  # data.root None: resolving it would build the embedded set
    with mock.patch("dpcgjax.data.build.ensure_dataset", side_effect=AssertionError("built data")):
        assert gan._ed_data_root(tiny_ed_run, cfg).resolve() == tiny_root.resolve()


class _Reached(Exception):
    pass


def test_the_gan_command_finishes_an_interrupted_ed_first(tmp_path, tiny_ed_cfg, tiny_root):
    ed_dir, gan_dir = tmp_path / "E", tmp_path / "G"
    short = dataclasses.replace(tiny_ed_cfg, num_steps=4, eval_every=4, ckpt_every=2)
    ed.train_and_evaluate(short, ed_dir, time_limit_s=0)  # one step, then stopped
    assert not trainer.finished(ed_dir)

    def reached(cfg, workdir, ed_workdir, data, time_limit_s=None):
        assert trainer.finished(ed_dir) and ed_workdir == ed_dir
        raise _Reached

    argv = ["--config", "tiny", "--ed-workdir", str(ed_dir), "--workdir", str(gan_dir)]
    with mock.patch.object(gan, "train_and_evaluate", side_effect=reached):
        with pytest.raises(_Reached):
            gan.main([*argv, "--data", str(tiny_root)])
    steps = loop.Checkpoints(ed_dir)
    assert steps.latest_step() == short.num_steps
    steps.close()


def test_an_interrupt_while_the_gan_command_trains_its_ed_names_the_ed_folder(tmp_path, capsys):
    ed_dir, gan_dir = tmp_path / "E", tmp_path / "G"
    argv = ["--config", "tiny", "--ed-workdir", str(ed_dir), "--workdir", str(gan_dir)]
    stop = loop.Interrupted(10, signal.SIGTERM)
    with mock.patch.object(ed, "train_and_evaluate", side_effect=stop):
        with pytest.raises(SystemExit) as e:
            gan.main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 128 + signal.SIGTERM
    assert f"step 10 is saved in {ed_dir};" in err and str(gan_dir) not in err


def test_gan_refuses_to_resume_on_changed_encoder_weights(tiny_gan_run, tiny_ed_cfg, tmp_path):
    workdir, _, _ = tiny_gan_run
    ed_dir, gan_dir = tmp_path / "E", tmp_path / "G"
    shutil.copytree(json.loads((workdir / "ed.json").read_text())["ed_workdir"], ed_dir)
    shutil.copytree(workdir, gan_dir)
    side = json.loads((gan_dir / "ed.json").read_text())
    (gan_dir / "ed.json").write_text(json.dumps(dict(side, ed_workdir=str(ed_dir))))
    other = dataclasses.replace(tiny_ed_cfg, num_steps=2, eval_every=2, ckpt_every=2, seed=5)
    ed.train_and_evaluate(other, tmp_path / "E2")
    shutil.rmtree(ed_dir)
    shutil.copytree(tmp_path / "E2", ed_dir)  # same folder, other weights
    before = (gan_dir / "ed.json").read_bytes()
    _, cfg = C.preset("tiny")
    with pytest.raises(ValueError, match="ed_params_sha256") as e:
        gan.train_and_evaluate(dataclasses.replace(cfg, epochs=2), gan_dir, ed_dir)
    assert "\n" not in str(e.value) and (gan_dir / "ed.json").read_bytes() == before


def test_gan_accepts_its_ed_folder_in_another_spelling(tiny_gan_run, monkeypatch):
    workdir, _, _ = tiny_gan_run
    ed_dir = json.loads((workdir / "ed.json").read_text())["ed_workdir"]
    monkeypatch.chdir(ed_dir)
    spelled = os.path.join("..", os.path.basename(ed_dir))
    _, cfg = C.preset("tiny")
    with mock.patch.object(gan, "load_packed", side_effect=_Reached):  # open_run passed
        with pytest.raises(_Reached):
            gan.train_and_evaluate(dataclasses.replace(cfg, epochs=1), workdir, spelled)


def test_a_run_of_another_kind_is_named_not_offered_for_deletion(tiny_gan_run, tiny_ed_run):
    workdir, _, _ = tiny_gan_run
    with pytest.raises(ValueError, match="holds a GAN run, not an encoder-decoder run") as e:
        ed.init_params(str(workdir), None)  # --init-from GANRUN
    assert "delete" not in str(e.value)
    with pytest.raises(ValueError, match="holds an encoder-decoder run, not a GAN run"):
        runs.load_gan(tiny_ed_run, 128)


def test_training_into_a_run_of_another_kind_names_what_it_holds(
    tiny_gan_run, tiny_ed_run, tiny_ed_cfg, tiny_root
):
    # Its config read as this kind's was misreported ("holds a run of num_steps 60000;
    # num_steps 30 would shorten it").
    from dpcgjax.train import classifier

    workdir, _, _ = tiny_gan_run
    files = {d: (d / "config.json").read_bytes() for d in (workdir, tiny_ed_run)}
    with pytest.raises(ValueError, match="holds a GAN run, not an encoder-decoder run") as e:
        ed.train_and_evaluate(tiny_ed_cfg, workdir)
    assert "shorten" not in str(e.value) and "delete" not in str(e.value)
    _, cfg = C.preset("tiny")
    with pytest.raises(ValueError, match="holds an encoder-decoder run, not a GAN run") as e:
        gan.train_and_evaluate(dataclasses.replace(cfg, epochs=1), tiny_ed_run, tiny_ed_run)
    assert "shorten" not in str(e.value)
    with pytest.raises(ValueError, match="holds an encoder-decoder run, not a classifier run"):
        classifier.train_classifier(C.classifier_preset("tiny"), tiny_root, tiny_ed_run)
    assert {d: (d / "config.json").read_bytes() for d in files} == files


def test_export_weights_without_the_suffix_names_the_file_it_wrote(tiny_ed_run, tmp_path, capsys):
    from dpcgjax.__main__ import main

    main(["export-weights", "--ed", str(tiny_ed_run), "--out", str(tmp_path / "w")])
    assert f"wrote {tmp_path / 'w.npz'} (" in capsys.readouterr().out


def test_export_weights_of_a_gan_run_as_the_ed_is_one_line(tiny_gan_run, tmp_path, main_fails):
    from dpcgjax.__main__ import main

    workdir, _, _ = tiny_gan_run
    argv = ["export-weights", "--ed", str(workdir), "--out", str(tmp_path / "w.npz")]
    code, line = main_fails(main, argv)
    assert code == 2 and "holds a GAN run, not an encoder-decoder run" in line
    assert "delete" not in line and not (tmp_path / "w.npz").exists()


def test_export_weights_takes_the_checkpoint_it_is_asked_for(tiny_ed_run, tmp_path):
    from dpcgjax.__main__ import main
    from dpcgjax.weights_format import load_weights

    for which in ("best", "latest"):
        out = tmp_path / f"{which}.npz"
        main(["export-weights", "--ed", str(tiny_ed_run), "--out", str(out), "--checkpoint", which])
        params, _, _, _ = load_weights(out)
        want, _ = runs.load_ed(tiny_ed_run, which)
        for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(want)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b, np.float16), rtol=1e-3)
