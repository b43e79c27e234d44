"""Research probe: is the risk head short of inputs the teacher's labels depend on?
(docs/results_learning.md, research log, "Session 13".)

The planner teacher's rollouts, whose collision shares are the risk head's labels, know two
things the learner's ``central`` rows do not: whether each instructed driver has reacted
(``belief=reported``; the learner's optional ``reported`` flag, docs/model.md §6) and the
scenario's background speed ``v_b``, the IDM desired speed towards which every vehicle
accelerates again (under ``realistic`` the speeds fall below it from the start, so the rows do
not show it). A risk head without them sees the mean over what they could be.

``collect`` runs a ``distill_central`` run's deployed policy (its Q-network masked by its own
head at its trained ``risk_tau``, frozen) on fresh training scenarios and labels every state
it visits as ``scripts/risk_dagger.py --labels greedy`` does (the two best valid actions by
Q-value and the action taken, 32 teacher rollouts each), storing the rows with both extra
columns. ``fit`` trains fresh risk heads of the run's shape on those labels alone, one per
input set (``central``; ``reported``: + the reacted flag; ``reported_vb``: + ``v_b``), on the
same bootstrap rows (paired), and masks the run's Q-network with each at ``TAU``:

    python scripts/risk_inputs.py collect RUN STEPS OUT.pt [--mask HEADS.pt:INPUT@TAU] [--stream S]
    python scripts/risk_inputs.py fit RUN OUT.pt[+OUT2.pt...] UPDATES SCENARIOS TAU [INPUTS,...]
    python scripts/risk_inputs.py export RUN OUT.pt[+OUT2.pt...] UPDATES INPUT TAU NEW_RUN

Session 14 (DAgger for the risk head): ``--mask`` deploys the run's Q-network masked by a head
that ``fit`` saved (``HEADS.pt``, its ``INPUT`` head, at ``TAU``) instead of the run's own
head, so the next labels come from the states and actions of the policy that head makes;
``--stream S`` draws the scenarios and the teacher's rollouts from their own stream ``S``
(without it, the Session-13 streams, so those files reproduce); ``fit`` on ``A.pt+B.pt`` fits
on the union of the label files (heads saved beside the first, named after all of them).
``export`` writes a run folder of the run's Q-network and the ``INPUT`` head ``fit`` saved for
those label files (config ``risk_observation: INPUT``, ``risk_tau: TAU``; its ``best``
checkpoint only, so it evaluates but does not resume) that ``dqjl evaluate`` reads as any run.
An ``INPUT`` of ``fit`` (and of ``--mask`` and ``export``) may be ``INPUT/J``: the ``J``-th
further fit on the same rows (same held-out 10%, its own bootstrap, batches and
initialisation), for the fit-to-fit spread. ``fit`` also prints the share of the greedy
(unmasked) actions the head vetoes along the masked policy's own episodes, to compare heads
at matched veto rates.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

from dqjl_marl import core
from dqjl_marl.core import observation as obs_mod
from dqjl_marl.core.observation import action_mask
from dqjl_marl.policies import rollout
from dqjl_marl.train import dqfd
from dqjl_marl.train.central_dqn import greedy_actions
from dqjl_marl.train.qpolicy import QPolicy
from dqjl_marl.train.resolve import resolve_policy
from dqjl_marl.train.risk_head import Columns, RiskMaskedQ
from dqjl_marl.train.set_networks import RelationQNetwork
from dqjl_marl.train.teachers import PlannerTeacher

sys.path.insert(0, str(Path(__file__).parent))
from policy_probe import report, scenarios
from risk_dagger import advance, label_actions
from risk_refit import train_head, val_loss

V_SCALE = 10.0  # m/s per unit of the v_b column


def with_vb(state) -> np.ndarray:
    """``(B, K, 8)``: the ``reported`` rows and ``v_b / V_SCALE`` (zero on empty rows)."""
    rep = obs_mod.central_reported(state)
    act = (state.real & ~state.departed).astype(np.float32)
    vb = (np.asarray(state.v_b, dtype=np.float32)[:, None] / V_SCALE) * act
    return np.concatenate([rep, vb[..., None]], axis=-1)


# probe-only input set, registered so that the set networks and QPolicy read it as any other
obs_mod.LEARNER_OBSERVATIONS["reported_vb"] = (with_vb, (*obs_mod.REPORTED_FEATURES, "v_b"))
INPUTS = {"central": 6, "reported": 7, "reported_vb": 8}


def masked_q(model, head, name: str, tau: float) -> RiskMaskedQ:
    """The run's Q-network (its ``central`` columns, :class:`Columns`) masked at ``tau`` by
    ``head``, which reads the rows ``name``; the model reads those rows."""
    return RiskMaskedQ(Columns(model.q, obs_mod.CENTRAL_DIM, name), head.eval(), tau)


class CountingQPolicy(QPolicy):
    """:class:`QPolicy` of a :class:`RiskMaskedQ` that counts, over the rows still running,
    the decisions and those whose unmasked greedy action the risk head vetoes."""

    def actions(self, state):
        act = super().actions(state)
        with torch.no_grad():
            obs = torch.from_numpy(self.observe(state))
            q = self.model.q(obs)
            q = torch.where(torch.from_numpy(action_mask(state)), q, torch.finfo(q.dtype).min)
        run = ~state.done
        self.decisions = getattr(self, "decisions", 0) + int(run.sum())
        self.vetoed = getattr(self, "vetoed", 0) + int((run & (q.argmax(-1).numpy() != act)).sum())
        return act


def masked_by(model, params, embed_dim: int, spec: str):
    """The run's Q-network masked by the ``INPUT`` head of a heads file ``HEADS.pt:INPUT@TAU``
    (``fit``'s output), reading that input's rows."""
    path, _, rest = spec.rpartition(":")
    key, _, tau = rest.partition("@")
    name = key.partition("/")[0]
    if not path or name not in INPUTS or not tau:
        raise SystemExit(f"--mask {spec!r} is invalid; valid: HEADS.pt:INPUT[/J]@TAU with INPUT "
                         f"one of {', '.join(INPUTS)}")
    head = RelationQNetwork(params, embed_dim, observation=name)
    head.load_state_dict(torch.load(path, weights_only=True)[key])
    return masked_q(model, head, name, float(tau))


def collect(run: str, steps: int, out: str, envs: int = 32, verify: int = 32,
            mask: str | None = None, stream: int | None = None) -> None:
    torch.set_num_threads(1)
    if Path(out).exists():
        raise SystemExit(f"OUT {out} exists; pick a new file (nothing was written)")
    model, cfg, params = dqfd.load_model(Path(run), "best")
    model.eval()
    deployed = masked_by(model, params, cfg.embed_dim, mask) if mask else model
    width = INPUTS[deployed.observation] if mask else obs_mod.CENTRAL_DIM
    tail = [] if stream is None else [stream]
    teacher = PlannerTeacher(np.random.default_rng([cfg.seed, 9202, *tail]), cfg.teacher,
                                  record=True)
    scen_rng = np.random.default_rng([cfg.seed, 9201, *tail])  # fresh training scenarios
    s = core.sample(params, core.keys_from_generator(scen_rng, envs))
    rows, ns, ks = [], [], []
    episodes = collisions = 0
    t0 = time.perf_counter()
    for step in range(steps):
        obs, valid, wide = obs_mod.central(s), action_mask(s), with_vb(s)
        with torch.no_grad():
            q = model.q(torch.from_numpy(obs))
        taken = greedy_actions(deployed, np.ascontiguousarray(wide[..., :width]) if mask
                               else obs, valid)
        teacher.counts = (np.zeros((envs, params.n_actions)), np.zeros((envs, params.n_actions)))
        teacher.verify(s, params, label_actions(q, valid, taken, 2), verify)
        n, k = teacher.counts
        keep = n.sum(axis=1) > 0
        rows.append(wide[keep])
        ns.append(n[keep])
        ks.append(k[keep])
        s, done, hit = advance(s, taken, params, scen_rng)
        episodes, collisions = episodes + done, collisions + hit
        if (step + 1) % 250 == 0 or step + 1 == steps:
            print(f"step {step + 1}: {sum(len(r) for r in rows)} label rows, {episodes} "
                  f"episodes, {collisions} collided, {time.perf_counter() - t0:.0f} s",
                  flush=True)
    torch.save({"obs": torch.from_numpy(np.concatenate(rows)),
                "n": torch.from_numpy(np.concatenate(ns)).float(),
                "k": torch.from_numpy(np.concatenate(ks)).float(),
                "run": run, "steps": steps, "episodes": episodes, "collided": collisions}, out)
    print(f"wrote {out}", flush=True)


def heads_file(labels: str, updates: int) -> Path:
    """Where ``fit`` saves the heads fit on the label files ``labels`` (``A.pt+B.pt``)."""
    files = labels.split("+")
    return Path(files[0]).with_name("+".join(Path(f).stem for f in files)
                                    + f".heads{updates}.pt")


def export(run: str, labels: str, updates: int, name: str, tau: float, out: str) -> None:
    import dataclasses
    import json
    import shutil

    import yaml

    from dqjl_marl.train import checkpoint as ckpt

    dst = Path(out)
    if dst.exists():
        raise SystemExit(f"NEW_RUN {out} exists; pick a new folder (nothing was written)")
    heads = heads_file(labels, updates)
    if not heads.is_file() or name not in torch.load(heads, weights_only=True):  # INPUT[/J]
        raise SystemExit(f"no {name} head in {heads}; run fit on {labels} first")
    src = Path(run) / "checkpoints" / "best.pt"
    data = ckpt.load(src, dqfd.DQfDTrainer.CHECKPOINT_FORMAT)  # read once: weights and the rest
    cfg = dqfd.load_run_config(Path(run))
    params = dqfd.cdqn.scenario_params(cfg.scenario, cfg.env_overrides)
    conf = yaml.safe_load((Path(run) / "config.yaml").read_text())
    key, name = name, name.partition("/")[0]
    conf.update(risk_observation=name, risk_tau=float(tau))
    new_cfg = dataclasses.replace(cfg, risk_observation=name, risk_tau=float(tau))
    model = dqfd.make_model(new_cfg, params)
    q = model.q.net if hasattr(model.q, "net") else model.q
    q.load_state_dict({k[2:]: v for k, v in data["model"].items() if k.startswith("q.")})
    model.risk.load_state_dict(torch.load(heads, weights_only=True)[key])
    data["model"] = model.state_dict()
    data.pop("risk", None)  # the old head's optimizer and rows; the folder does not resume
    data.pop("format", None)
    shutil.copytree(run, dst, ignore=shutil.ignore_patterns("*.pt", "eval.json"))
    (dst / "config.yaml").write_text(yaml.safe_dump(conf, sort_keys=False))
    ckpt.save(dst / "checkpoints" / "best.pt", data, dqfd.DQfDTrainer.CHECKPOINT_FORMAT)
    (dst / "refit.json").write_text(json.dumps(
        {"source_run": run, "labels": labels.split("+"), "updates": updates, "heads": str(heads),
         "head": key, "risk_observation": name, "risk_tau": float(tau)}, indent=1))
    print(f"wrote {dst}", flush=True)


def fit(run: str, labels: str, updates: int, which: str, tau: float,
        inputs: list[str]) -> None:
    torch.set_num_threads(1)
    model, cfg, params = dqfd.load_model(Path(run), "best")
    files = labels.split("+")
    datas = [torch.load(f, map_location="cpu", weights_only=False) for f in files]
    obs, n, k = (torch.cat([d[key] for d in datas]) for key in ("obs", "n", "k"))
    N = obs.shape[0]
    g = torch.Generator().manual_seed(cfg.seed)
    perm = torch.randperm(N, generator=g)
    val, train = perm[: N // 10], perm[N // 10:]
    g_state = g.get_state()
    state = scenarios(which, params)
    _, siren, _ = rollout(params, resolve_policy("siren"), state, seed=0)
    heads_path = heads_file(labels, updates)
    saved = torch.load(heads_path, weights_only=True) if heads_path.exists() else {}
    for name in inputs:
        base, _, rep_no = name.partition("/")  # INPUT/J: the J-th independent fit (J >= 1)
        if base not in INPUTS or (rep_no and not rep_no.isdigit()):
            raise SystemExit(f"input {name!r} is invalid; valid: one of {', '.join(INPUTS)}, "
                             "optionally /J for the J-th further fit")
        j = int(rep_no or 0)
        if j:  # the same held-out rows; its own bootstrap, batches and initialisation
            g.manual_seed(cfg.seed + 1000 * j)
        else:
            g.set_state(g_state)
        boot = train[torch.randint(train.numel(), (train.numel(),), generator=g)]
        batches = torch.randint(boot.numel(), (updates, 128), generator=g)  # paired across inputs
        F = INPUTS[base]
        torch.manual_seed(cfg.seed + 100 + j)
        head = RelationQNetwork(params, cfg.embed_dim, observation=base)
        rep = {"obs": obs[..., :F], "n": n, "k": k}
        if name in saved:
            head.load_state_dict(saved[name])
        else:
            t = time.perf_counter()
            train_head(head, rep, (boot[i] for i in batches), cfg.lr, cfg.grad_clip)
            print(f"{name}: {updates} updates in {time.perf_counter() - t:.0f} s", flush=True)
            saved[name] = head.state_dict()
            tmp = heads_path.with_suffix(".tmp")  # atomic: a crash keeps the earlier heads
            torch.save(saved, tmp)
            tmp.replace(heads_path)
        head.eval()
        print(f"{name}: val loss {val_loss(head, rep, val):.4f} ({val.numel()} of {N} rows)",
              flush=True)
        pol = CountingQPolicy(masked_q(model, head, base, tau), name=f"{name}@{tau}")
        report(f"{run} inputs {name:11s} tau {tau:.3f}", pol, params, state, siren)
        print(f"  vetoes {pol.vetoed} of {pol.decisions} greedy actions "
              f"({100 * pol.vetoed / max(pol.decisions, 1):.1f}%)", flush=True)


if __name__ == "__main__":
    a = sys.argv[1:]
    if a[0] == "collect":
        bad = len(a[4:]) % 2
        opt = {} if bad else dict(zip(a[4::2], a[5::2], strict=True))
        if bad or set(opt) - {"--mask", "--stream"}:
            raise SystemExit(f"collect options {a[4:]} are invalid; valid: --mask "
                             "HEADS.pt:INPUT@TAU, --stream S")
        collect(a[1], int(a[2]), a[3], mask=opt.get("--mask"),
                stream=int(opt["--stream"]) if "--stream" in opt else None)
    elif a[0] == "fit":
        fit(a[1], a[2], int(a[3]), a[4], float(a[5]),
            a[6].split(",") if len(a) > 6 else list(INPUTS))
    elif a[0] == "export":
        export(a[1], a[2], int(a[3]), a[4], float(a[5]), a[6])
    else:
        raise SystemExit(f"command {a[0]!r} is invalid; valid: collect, fit, export")
