"""Tests of assemblerl.policy: the GCN features extractor and the PPO policy kwargs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from sb3_contrib import MaskablePPO
from stable_baselines3 import PPO

from assemblerl.policy import (
    AssemblyGCNExtractor,
    ObservationSpaceError,
    graph_shape,
    policy_kwargs,
)

SITES = 6
FEATURE_DIM = 256


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ----------------------------------------------------------------------------- helpers


def n_actions(n_parts: int) -> int:
    return n_parts * (n_parts - 1) // 2 * SITES * SITES


def obs_space(n_parts: int) -> spaces.Dict:
    m = (SITES + 1) * n_parts
    return spaces.Dict(
        {
            "node_features": spaces.Box(-np.inf, np.inf, shape=(m, FEATURE_DIM), dtype=np.float32),
            "adjacency": spaces.Box(0.0, 1.0, shape=(m, m), dtype=np.float32),
            "action_mask": spaces.MultiBinary(n_actions(n_parts)),
        }
    )


def site_index(n_parts: int, part: int, site: int) -> int:
    return n_parts + SITES * part + site


def assembly_graph(
    n_parts: int, rng: np.random.Generator, connections: list[tuple[int, int, int, int]]
) -> tuple[np.ndarray, np.ndarray]:
    """Node features (random part rows, one-hot site rows) and adjacency, as the env builds
    them; ``connections`` are (part_i, site_k, part_j, site_l)."""
    m = (SITES + 1) * n_parts
    x = np.zeros((m, FEATURE_DIM), dtype=np.float32)
    x[:n_parts] = rng.normal(size=(n_parts, FEATURE_DIM))
    adj = np.zeros((m, m), dtype=np.float32)
    for i in range(n_parts):
        for k in range(SITES):
            s = site_index(n_parts, i, k)
            x[s, SITES * i + k] = 1.0
            adj[i, s] = adj[s, i] = 1.0
    for i, k, j, kk in connections:
        a, b = site_index(n_parts, i, k), site_index(n_parts, j, kk)
        adj[a, b] = adj[b, a] = 1.0
    return x, adj


def random_batch(n_parts: int, batch: int, seed: int = 0) -> dict[str, torch.Tensor]:
    rng = np.random.default_rng(seed)
    xs, adjs = [], []
    for _ in range(batch):
        i, j = sorted(rng.choice(n_parts, size=2, replace=False).tolist())
        conn = [(i, int(rng.integers(SITES)), j, int(rng.integers(SITES)))]
        x, adj = assembly_graph(n_parts, rng, conn)
        xs.append(x)
        adjs.append(adj)
    return {
        "node_features": torch.from_numpy(np.stack(xs)),
        "adjacency": torch.from_numpy(np.stack(adjs)),
        "action_mask": torch.ones((batch, n_actions(n_parts))),
    }


def extractor(n_parts: int, hidden: int = FEATURE_DIM, seed: int = 0) -> AssemblyGCNExtractor:
    torch.manual_seed(seed)
    return AssemblyGCNExtractor(obs_space(n_parts), hidden=hidden).eval()


def kipf_layer(conv, x: np.ndarray, adj: np.ndarray, relu: bool = True) -> np.ndarray:
    """ReLU(D^-1/2 (A + I) D^-1/2 X W^T + b), computed by hand in float64."""
    a = adj.astype(np.float64) + np.eye(len(adj))
    d = 1.0 / np.sqrt(a.sum(axis=1))
    w = conv.lin.weight.detach().double().numpy()
    b = conv.bias.detach().double().numpy()
    out = (d[:, None] * a * d[None, :]) @ (x @ w.T) + b
    return np.maximum(out, 0.0) if relu else out


class FakeAssemblyEnv(gym.Env):
    """Tiny env with the assembly observation layout: each step connects a random site
    pair of parts 0 and 1; reward 1 for an even action; 3 steps per episode."""

    def __init__(self, n_parts: int = 3) -> None:
        self.n_parts = n_parts
        self.observation_space = obs_space(n_parts)
        self.action_space = spaces.Discrete(n_actions(n_parts))
        self._mask = np.ones(n_actions(n_parts), dtype=np.int8)
        self._mask[1::2] = 0  # odd actions invalid, to exercise MaskablePPO
        self._t = 0
        self._conn: list[tuple[int, int, int, int]] = []
        self._parts = np.zeros((n_parts, FEATURE_DIM), dtype=np.float32)

    def _obs(self) -> dict[str, np.ndarray]:
        x, adj = assembly_graph(self.n_parts, np.random.default_rng(0), self._conn)
        x[: self.n_parts] = self._parts
        return {"node_features": x, "adjacency": adj, "action_mask": self._mask.copy()}

    def action_masks(self) -> np.ndarray:
        return self._mask.astype(bool)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._t = 0
        self._conn = []
        self._parts = self.np_random.normal(size=self._parts.shape).astype(np.float32)
        return self._obs(), {}

    def step(self, action):
        self._t += 1
        k, ll = self.np_random.integers(SITES, size=2)
        self._conn.append((0, int(k), 1, int(ll)))
        reward = float(int(action) % 2 == 0)
        return self._obs(), reward, self._t >= 3, False, {}


# ----------------------------------------------------------------------------- extractor


@pytest.mark.parametrize("n_parts", [3, 11])
@pytest.mark.parametrize("batch", [1, 4])
def test_output_shape(n_parts, batch):
    ext = extractor(n_parts)
    assert ext.features_dim == 7 * n_parts * FEATURE_DIM
    with torch.no_grad():
        out = ext(random_batch(n_parts, batch))
    assert out.shape == (batch, 7 * n_parts * FEATURE_DIM)
    assert out.dtype == torch.float32
    assert bool(torch.isfinite(out).all()) and bool((out >= 0).all())  # after a ReLU


def test_hidden_width_is_configurable():
    ext = extractor(3, hidden=32)
    assert ext.features_dim == 21 * 32
    assert len(ext.convs) == 3
    assert [c.out_channels for c in ext.convs] == [32, 32, 32]
    assert ext.convs[0].in_channels == FEATURE_DIM


def test_batched_equals_per_sample_loop():
    ext = extractor(11)
    obs = random_batch(11, 4, seed=1)
    with torch.no_grad():
        batched = ext(obs)
        single = torch.cat(
            [ext({k: v[b : b + 1] for k, v in obs.items()}) for b in range(4)], dim=0
        )
    np.testing.assert_allclose(batched.numpy(), single.numpy(), rtol=0, atol=1e-6)


@pytest.mark.parametrize("last_relu", [True, False])
def test_matches_hand_computed_kipf_propagation(last_relu):
    # last_relu=False: the official code's network, no ReLU after the third layer
    ext = extractor(3, hidden=16)
    ext.last_relu = last_relu
    obs = random_batch(3, 1, seed=2)
    x, adj = obs["node_features"][0].double().numpy(), obs["adjacency"][0].numpy()
    h = x
    for i, conv in enumerate(ext.convs):
        h = kipf_layer(conv, h, adj, relu=i < 2 or last_relu)
    with torch.no_grad():
        out = ext(obs)[0].reshape(21, 16).double().numpy()
    np.testing.assert_allclose(out, h, rtol=1e-5, atol=1e-5)
    assert (out.min() < 0.0) == (not last_relu)


def test_isolated_component_is_unaffected_by_other_nodes():
    """Part 2 and its sites are not connected to the rest: changing every other node's
    feature (and the other edges) leaves their embeddings unchanged."""
    ext = extractor(3)
    rng = np.random.default_rng(3)
    x, adj = assembly_graph(3, rng, [(0, 1, 1, 4)])
    x2, adj2 = assembly_graph(3, rng, [(0, 2, 1, 5), (0, 3, 1, 0)])
    x2[2] = x[2]
    comp = [2, *range(site_index(3, 2, 0), site_index(3, 2, SITES))]
    others = [j for j in range(21) if j not in comp]
    with torch.no_grad():
        z = ext.node_embeddings(torch.from_numpy(x)[None], torch.from_numpy(adj)[None])[0]
        z2 = ext.node_embeddings(torch.from_numpy(x2)[None], torch.from_numpy(adj2)[None])[0]
    np.testing.assert_allclose(z[comp].numpy(), z2[comp].numpy(), rtol=0, atol=1e-6)
    assert not np.allclose(z[others].numpy(), z2[others].numpy())


def test_node_embeddings_are_permutation_equivariant():
    ext = extractor(3)
    obs = random_batch(3, 1, seed=4)
    x, adj = obs["node_features"], obs["adjacency"]
    perm = torch.from_numpy(np.random.default_rng(4).permutation(21))
    with torch.no_grad():
        z = ext.node_embeddings(x, adj)
        zp = ext.node_embeddings(x[:, perm], adj[:, perm][:, :, perm])
    np.testing.assert_allclose(zp.numpy(), z[:, perm].numpy(), rtol=0, atol=1e-6)


def test_bad_observation_spaces_raise():
    with pytest.raises(ObservationSpaceError, match="Dict"):
        graph_shape(spaces.Box(0, 1, shape=(3, 3)))
    space = obs_space(3)
    with pytest.raises(ObservationSpaceError, match="adjacency"):
        AssemblyGCNExtractor(spaces.Dict({"node_features": space["node_features"]}))
    bad = spaces.Dict(
        {"node_features": space["node_features"], "adjacency": spaces.Box(0, 1, (20, 20))}
    )
    with pytest.raises(ObservationSpaceError, match="does not match node_features"):
        AssemblyGCNExtractor(bad)
    with pytest.raises(ValueError, match="hidden"):
        AssemblyGCNExtractor(space, hidden=0)


# ----------------------------------------------------------------------------- PPO


def test_policy_kwargs_layout():
    kw = policy_kwargs()
    assert kw["features_extractor_class"] is AssemblyGCNExtractor
    assert kw["features_extractor_kwargs"] == {"hidden": 256, "last_relu": True}
    official = policy_kwargs(last_relu=False)["features_extractor_kwargs"]
    assert AssemblyGCNExtractor(obs_space(2), **official).last_relu is False
    assert kw["net_arch"] == {"pi": [256, 256], "vf": [256, 256]}
    assert kw["activation_fn"] is torch.nn.ReLU
    assert policy_kwargs(64, (32,))["net_arch"] == {"pi": [32], "vf": [32]}
    with pytest.raises(ValueError, match="net_arch"):
        policy_kwargs(net_arch=(0,))


def _widths(net: torch.nn.Module) -> list[int]:
    return [m.out_features for m in net.modules() if isinstance(m, torch.nn.Linear)]


def test_paper_sized_policy_builds_and_predicts():
    env = FakeAssemblyEnv(3)
    model = PPO("MultiInputPolicy", env, policy_kwargs=policy_kwargs(), device="cpu", seed=0)
    assert model.policy.features_extractor.features_dim == 21 * 256
    assert _widths(model.policy.mlp_extractor.policy_net) == [256, 256]
    assert _widths(model.policy.mlp_extractor.value_net) == [256, 256]
    action, _ = model.predict(_fixed_obs(env), deterministic=True)
    assert env.action_space.contains(int(action))


def _fixed_obs(env: FakeAssemblyEnv) -> dict[str, np.ndarray]:
    obs, _ = env.reset(seed=123)
    return obs


@pytest.mark.parametrize("algo", [PPO, MaskablePPO], ids=["PPO", "MaskablePPO"])
def test_ppo_learns_saves_and_loads(algo, tmp_path):
    env = FakeAssemblyEnv(3)
    model = algo(
        "MultiInputPolicy",
        env,
        policy_kwargs=policy_kwargs(hidden=32, net_arch=(32, 32)),
        n_steps=32,
        batch_size=16,
        n_epochs=1,
        seed=0,
        device="cpu",
    )
    ext = model.policy.features_extractor
    assert isinstance(ext, AssemblyGCNExtractor) and ext.features_dim == 21 * 32
    assert _widths(model.policy.mlp_extractor.policy_net) == [32, 32]
    assert _widths(model.policy.mlp_extractor.value_net) == [32, 32]
    assert any(isinstance(m, torch.nn.ReLU) for m in model.policy.mlp_extractor.policy_net)
    model.learn(total_timesteps=64)
    assert model.num_timesteps == 64

    obs = _fixed_obs(FakeAssemblyEnv(3))
    extra = {"action_masks": env.action_masks()} if algo is MaskablePPO else {}
    action, _ = model.predict(obs, deterministic=True, **extra)
    assert env.action_space.contains(int(action))
    if algo is MaskablePPO:
        assert int(action) % 2 == 0  # masked actions are never chosen

    path = tmp_path / "model.zip"
    model.save(path)
    loaded = algo.load(path, device="cpu")
    assert isinstance(loaded.policy.features_extractor, AssemblyGCNExtractor)
    action2, _ = loaded.predict(obs, deterministic=True, **extra)
    assert int(action2) == int(action)
    batch = {k: np.stack([v, v]) for k, v in obs.items()}
    with torch.no_grad():
        t1, _ = model.policy.obs_to_tensor(batch)
        t2, _ = loaded.policy.obs_to_tensor(batch)
        np.testing.assert_array_equal(
            model.policy.predict_values(t1).numpy(), loaded.policy.predict_values(t2).numpy()
        )


def test_flat_and_matrix_env_layouts_give_the_same_features():
    from assemblerl.env import AssemblyEnv

    kw = dict(furniture="proc_stool_s1", encoder="descriptor", n_points=1000)
    flat, matrix = AssemblyEnv(**kw), AssemblyEnv(obs_layout="matrix", **kw)
    torch.manual_seed(0)
    ext_flat = AssemblyGCNExtractor(flat.observation_space, hidden=16)
    ext_matrix = AssemblyGCNExtractor(matrix.observation_space, hidden=16)
    ext_matrix.load_state_dict(ext_flat.state_dict())
    assert graph_shape(flat.observation_space) == graph_shape(matrix.observation_space) == (28, 256)
    as_tensors = [
        {k: torch.as_tensor(v)[None] for k, v in env.reset(seed=0)[0].items()}
        for env in (flat, matrix)
    ]
    assert torch.equal(ext_flat(as_tensors[0]), ext_matrix(as_tensors[1]))
