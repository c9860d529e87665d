"""RolloutStorage.minibatch: whole env sequences plus the matching initial LSTM state."""
import torch

from src.rollout.storage import RolloutStorage

T, B, HID = 5, 8, 4
OBS = (2, 2, 3)


def filled_storage(hidden=HID) -> RolloutStorage:
    """Every entry encodes its (t, env): value = 100 t + env, obs = 10 t + env, ..."""
    s = RolloutStorage(T, B, OBS, hidden)
    t = torch.arange(T).view(T, 1)
    e = torch.arange(B).view(1, B)
    code = (100 * t + e).float()
    s.obs[:] = (10 * t + e).to(torch.uint8).view(T, B, 1, 1, 1).expand(T, B, *OBS)
    s.first[:] = (t + e) % 3 == 0
    s.prev_action[:] = t * B + e
    s.prev_reward[:] = code + 0.5
    s.action[:] = t * B + e + 1
    s.logprob[:] = -code
    s.value[:] = code
    s.advantages[:] = code + 0.25
    s.returns[:] = code + 0.75
    if hidden is not None:
        s.init_state = (torch.arange(B).float().view(1, B, 1).expand(1, B, hidden).clone(),
                        -torch.arange(B).float().view(1, B, 1).expand(1, B, hidden).clone())
    return s


def test_minibatch_returns_whole_sequences_of_requested_envs():
    s = filled_storage()
    idx = torch.tensor([6, 1, 3])
    mb = s.minibatch(idx)
    assert set(RolloutStorage.SEQUENCE_KEYS) <= set(mb)
    for key in RolloutStorage.SEQUENCE_KEYS:
        full = getattr(s, key)
        assert mb[key].shape == (T, 3, *full.shape[2:]), key
        assert mb[key].dtype == full.dtype, key
        for j, env in enumerate(idx.tolist()):
            assert torch.equal(mb[key][:, j], full[:, env]), key
    # explicitly: column j of value is env idx[j] at every t
    expected = torch.tensor([[100 * t + e for e in (6, 1, 3)] for t in range(T)]).float()
    assert torch.equal(mb["value"], expected)
    assert mb["obs"][2, 0, 1, 1, 2].item() == 26
    h, c = mb["state"]
    assert h.shape == c.shape == (1, 3, HID)
    assert torch.equal(h[0, :, 0], torch.tensor([6.0, 1.0, 3.0]))
    assert torch.equal(c[0, :, 0], torch.tensor([-6.0, -1.0, -3.0]))


def test_minibatch_without_recurrent_state():
    s = filled_storage(hidden=None)
    assert s.init_state is None
    mb = s.minibatch(torch.tensor([0, 7]))
    assert "state" not in mb
    assert mb["value"].shape == (T, 2)


def test_permutation_chunks_cover_every_env_once():
    s = filled_storage()
    torch.manual_seed(0)
    for num_minibatches in (1, 2, 4, 8):
        perm = torch.randperm(B)
        seen = []
        for env_idx in perm.chunk(num_minibatches):
            mb = s.minibatch(env_idx)
            assert mb["value"].shape == (T, B // num_minibatches)
            envs = (mb["value"][0] % 100).long().tolist()          # decode env from value
            assert envs == env_idx.tolist()
            assert (mb["state"][0][0, :, 0].long()).tolist() == envs
            seen.extend(envs)
        assert sorted(seen) == list(range(B))


def test_store_extra_allocates_by_name():
    s = RolloutStorage(T, B, OBS, HID)
    for t in range(T):
        s.store_extra("alpha", t, torch.full((B, 3), float(t)))
    assert s.extras["alpha"].shape == (T, B, 3)
    assert torch.equal(s.extras["alpha"][:, 0, 0], torch.arange(T).float())


def test_the_storage_moves_to_the_learners_device_whole():
    """`to(device)`: every buffer, extra and the initial state on that device, same shapes and
    dtypes; minibatches are gathered there. (The meta device stands in for a GPU: it keeps
    shapes and dtypes and holds no data.) On its own device the storage is returned as it is."""
    import torch

    s = RolloutStorage(5, 3, {"features": (2, 2, 2), "target": (4,)}, obs_dtype={"features": "float16", "target": "float32"},
                       initial_state=(torch.zeros(1, 3, 6), torch.zeros(1, 3, 6), torch.zeros(1, 3, 2)))
    s.store_extra("dropout_masks", 0, torch.ones(3, 2, 4, 1, 1, dtype=torch.bool))
    s.store_extra("alpha", 0, torch.ones(3, 6))
    assert s.to("cpu") is s and s.device.type == "cpu"
    m = s.to("meta")
    assert m is not s and m.device.type == "meta" and s.obs["features"].device.type == "cpu"  # a copy
    for name in (*RolloutStorage.FIELDS, "next_first"):
        for mine, theirs in ((getattr(m, name), getattr(s, name)),) if name != "obs" else \
                ((m.obs[k], s.obs[k]) for k in s.obs):
            assert mine.device.type == "meta" and mine.shape == theirs.shape and mine.dtype == theirs.dtype, name
    assert all(x.device.type == "meta" for x in (*m.init_state, *m.extras.values()))
    m.store_extra("mu", 0, torch.ones(3, 6, device="meta"))
    assert m.extras["mu"].device.type == "meta"
    batch = m.minibatch(torch.tensor([2, 0]))
    assert batch["obs"]["features"].device.type == "meta" and batch["obs"]["features"].shape == (5, 2, 2, 2, 2)
    assert batch["dropout_masks"].shape == (5, 2, 2, 4, 1, 1) and batch["state"][2].shape == (1, 2, 2)


def test_a_segment_survives_the_trip_between_processes_field_by_field():
    """A3C's workers report their segments as numpy arrays (to_arrays); from_arrays gives back
    every buffer, extra, the next_first flags and the initial state, with their dtypes."""
    import torch

    g = torch.Generator().manual_seed(0)
    s = RolloutStorage(4, 1, {"features": (2, 2, 2), "target": (3,)}, obs_dtype={"features": "float16", "target": "float32"},
                       initial_state=(torch.randn(1, 1, 5, generator=g), torch.randn(1, 1, 5, generator=g),
                                      torch.softmax(torch.randn(1, 1, 6, generator=g), -1)))
    for name in RolloutStorage.FIELDS:
        buf = getattr(s, name)
        for x in (buf.values() if isinstance(buf, dict) else [buf]):
            x.copy_((torch.rand(x.shape, generator=g) * 6).to(x.dtype))
    s.store_extra("logits", 0, torch.randn(1, 6, generator=g))
    s.store_extra("dropout_masks", 2, torch.rand(1, 2, 4, 1, 1, generator=g) > 0.5)
    s.next_first = torch.tensor([True])
    back = RolloutStorage.from_arrays(s.to_arrays())
    assert (back.num_steps, back.num_envs) == (4, 1) and back.device.type == "cpu"
    for name in RolloutStorage.FIELDS:
        mine, theirs = getattr(back, name), getattr(s, name)
        pairs = [(mine[k], theirs[k]) for k in theirs] if isinstance(theirs, dict) else [(mine, theirs)]
        for m, t in pairs:
            assert m.dtype == t.dtype and torch.equal(m, t), name
    assert set(back.extras) == {"logits", "dropout_masks"} and back.extras["dropout_masks"].dtype == torch.bool
    assert all(torch.equal(back.extras[k], s.extras[k]) for k in s.extras)
    assert torch.equal(back.next_first, s.next_first)
    assert all(torch.equal(a, b) for a, b in zip(back.init_state, s.init_state)) and len(back.init_state) == 3
