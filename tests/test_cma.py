"""The CMA policy, tiny config, 16x16 images: shapes, masking, gradients, compiles, learning."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from phinav_jax.policy import cma

CONFIG = cma.CMAConfig.tiny(vocab_size=50)
SIZE = 16
L = 12


def random_obs(key: jax.Array, batch: tuple[int, ...] = ()) -> dict[str, jax.Array]:
    k1, k2 = jax.random.split(key)
    rgb = jax.random.randint(k1, (*batch, SIZE, SIZE, 3), 0, 256).astype(jnp.uint8)
    depth = jax.random.uniform(k2, (*batch, SIZE, SIZE), maxval=10.0)
    return {"rgb": rgb, "depth": depth}


def random_tokens(rng: np.random.Generator, length: int, max_len: int = L) -> jax.Array:
    ids = np.zeros(max_len, np.int32)
    ids[:length] = rng.integers(1, CONFIG.vocab_size, size=length)
    return jnp.asarray(ids)


@pytest.fixture(scope="module")
def params():
    return cma.init(CONFIG, jax.random.key(0), obs_shape=(SIZE, SIZE))


@pytest.fixture(scope="module")
def step_fn():
    return jax.jit(cma.step, static_argnums=1)


@pytest.fixture(scope="module")
def encode_fn():
    return jax.jit(cma.encode_instruction, static_argnums=1)


def run(params, step_fn, encode_fn, obs, tokens, carry=None):
    carry = cma.initial_carry(CONFIG) if carry is None else carry
    return step_fn(params, CONFIG, obs, encode_fn(params, CONFIG, tokens), carry)


def test_shapes_and_finite(params, step_fn, encode_fn):
    tokens = random_tokens(np.random.default_rng(0), 7)
    instruction = encode_fn(params, CONFIG, tokens)
    assert instruction.features.shape == (L, CONFIG.instruction_dim)
    np.testing.assert_array_equal(instruction.mask, np.arange(L) < 7)
    logits, carry, aux = step_fn(
        params, CONFIG, random_obs(jax.random.key(1)), instruction, cma.initial_carry(CONFIG)
    )
    assert logits.shape == (cma.NUM_ACTIONS,)
    assert carry.h1.shape == carry.h2.shape == (CONFIG.hidden_size,)
    assert carry.prev_action.shape == () and int(carry.prev_action) == cma.START_ACTION
    assert aux["progress"].shape == ()
    for x in (logits, carry.h1, carry.h2, aux["progress"]):
        assert np.all(np.isfinite(x))
    assert not np.allclose(carry.h1, 0) and not np.allclose(carry.h2, 0)


def test_other_image_sizes_and_the_default_config():
    """Shapes only (`jax.eval_shape`): compiling the default config's init takes seconds."""
    config = cma.CMAConfig()
    p = jax.eval_shape(lambda k: cma.init(config, k, obs_shape=(32, 24)), jax.random.key(0))
    obs = {"rgb": jnp.zeros((32, 24, 3), jnp.uint8), "depth": jnp.ones((32, 24))}
    logits, carry = jax.eval_shape(
        lambda p: cma.apply(p, config, obs, jnp.array([4, 9, 2, 0, 0]), cma.initial_carry(config)),
        p,
    )
    assert logits.shape == (4,) and carry.h1.shape == carry.h2.shape == (512,)
    assert p["depth_linear"]["kernel"].shape == (4 * 3 * 32, 128)  # 32x24 -> 4x3 cells
    assert 1_000_000 < cma.num_params(p) < 10_000_000


def test_padding_does_not_change_the_result(params, step_fn, encode_fn):
    rng = np.random.default_rng(2)
    obs = random_obs(jax.random.key(2))
    short = random_tokens(rng, 6, max_len=6)
    padded = jnp.concatenate([short, jnp.zeros(14, jnp.int32)])
    a = encode_fn(params, CONFIG, short)
    b = encode_fn(params, CONFIG, padded)
    np.testing.assert_allclose(a.features, b.features[:6], atol=1e-6)
    np.testing.assert_array_equal(b.features[6:], 0.0)
    carry_a = carry_b = cma.initial_carry(CONFIG)
    for t in range(3):  # several steps, so GRU states built on the text are compared too
        la, carry_a, aux_a = step_fn(params, CONFIG, obs, a, carry_a)
        lb, carry_b, aux_b = step_fn(params, CONFIG, obs, b, carry_b)
        np.testing.assert_allclose(la, lb, atol=1e-5)
        np.testing.assert_allclose(aux_a["progress"], aux_b["progress"], atol=1e-5)
        carry_a = carry_a.replace(prev_action=jnp.int32(t))
        carry_b = carry_b.replace(prev_action=jnp.int32(t))


def test_the_backward_lstm_sees_the_whole_instruction(params, encode_fn):
    """Changing the last real token changes the features of the first one (backward LSTM)."""
    tokens = random_tokens(np.random.default_rng(3), 5)
    other = tokens.at[4].set(tokens[4] % (CONFIG.vocab_size - 1) + 1)
    a, b = encode_fn(params, CONFIG, tokens), encode_fn(params, CONFIG, other)
    h = CONFIG.instruction_hidden
    np.testing.assert_allclose(a.features[0, :h], b.features[0, :h], atol=1e-7)  # forward
    assert np.abs(a.features[0, h:] - b.features[0, h:]).max() > 1e-6  # backward


def test_instruction_and_image_matter(params, step_fn, encode_fn):
    rng = np.random.default_rng(4)
    obs = random_obs(jax.random.key(4))
    tokens = random_tokens(rng, 8)
    base, _, _ = run(params, step_fn, encode_fn, obs, tokens)
    other_text, _, _ = run(params, step_fn, encode_fn, obs, random_tokens(rng, 8))
    other_rgb = dict(obs, rgb=random_obs(jax.random.key(5))["rgb"])
    other_depth = dict(obs, depth=random_obs(jax.random.key(6))["depth"])
    for changed in (
        other_text,
        run(params, step_fn, encode_fn, other_rgb, tokens)[0],
        run(params, step_fn, encode_fn, other_depth, tokens)[0],
    ):
        assert np.abs(changed - base).max() > 1e-6


def test_progress_in_range(params, step_fn, encode_fn):
    big = jax.tree_util.tree_map(lambda x: 20.0 * x, params)  # saturate the tanh
    for k in range(3):
        obs = random_obs(jax.random.key(10 + k))
        tokens = random_tokens(np.random.default_rng(k), 5 + k)
        for p in (params, big):
            _, _, aux = run(p, step_fn, encode_fn, obs, tokens)
            assert -1.0 <= float(aux["progress"]) <= 1.0


def test_vmap_and_scan(params, encode_fn):
    rng = np.random.default_rng(5)
    obs = random_obs(jax.random.key(7), batch=(3,))
    tokens = jnp.stack([random_tokens(rng, n) for n in (3, 7, 12)])
    vencode = jax.jit(jax.vmap(cma.encode_instruction, in_axes=(None, None, 0)), static_argnums=1)
    instructions = vencode(params, CONFIG, tokens)
    carries = jax.vmap(lambda _: cma.initial_carry(CONFIG))(jnp.arange(3))
    vstep = jax.jit(jax.vmap(cma.step, in_axes=(None, None, 0, 0, 0)), static_argnums=1)
    logits, carries2, aux = vstep(params, CONFIG, obs, instructions, carries)
    assert logits.shape == (3, 4) and carries2.h1.shape == (3, CONFIG.hidden_size)
    assert aux["progress"].shape == (3,)
    one, _, _ = jax.jit(cma.step, static_argnums=1)(
        params,
        CONFIG,
        jax.tree_util.tree_map(lambda x: x[1], obs),
        encode_fn(params, CONFIG, tokens[1]),
        cma.initial_carry(CONFIG),
    )
    np.testing.assert_allclose(logits[1], one, atol=1e-5)

    def body(carry, obs_t):
        logits, carry, _ = cma.step(params, CONFIG, obs_t, instructions_0, carry)
        return carry.replace(prev_action=jnp.argmax(logits).astype(jnp.int32)), logits

    instructions_0 = encode_fn(params, CONFIG, tokens[0])
    seq = random_obs(jax.random.key(8), batch=(5,))
    carry, scanned = jax.jit(lambda s: jax.lax.scan(body, cma.initial_carry(CONFIG), s))(seq)
    assert scanned.shape == (5, 4) and np.all(np.isfinite(scanned))
    loop_carry, jit_body = cma.initial_carry(CONFIG), jax.jit(body)
    for t in range(5):
        obs_t = jax.tree_util.tree_map(lambda x, t=t: x[t], seq)
        loop_carry, lt = jit_body(loop_carry, obs_t)
        np.testing.assert_allclose(scanned[t], lt, atol=1e-5)
    assert int(carry.prev_action) == int(jnp.argmax(scanned[-1]))


def test_reset_carry():
    key1, key2 = jax.random.split(jax.random.key(9))
    carry = cma.Carry(
        h1=jax.random.normal(key1, (3, CONFIG.hidden_size)),
        h2=jax.random.normal(key2, (3, CONFIG.hidden_size)),
        prev_action=jnp.array([1, 2, 3], jnp.int32),
    )
    reset = cma.reset_carry(carry, jnp.array([False, True, False]))
    init = cma.initial_carry(CONFIG)
    np.testing.assert_array_equal(reset.h1[1], init.h1)
    np.testing.assert_array_equal(reset.h2[1], init.h2)
    np.testing.assert_array_equal(reset.h1[jnp.array([0, 2])], carry.h1[jnp.array([0, 2])])
    np.testing.assert_array_equal(reset.prev_action, [1, cma.START_ACTION, 3])
    single = cma.reset_carry(jax.tree_util.tree_map(lambda x: x[0], carry), jnp.bool_(True))
    assert int(single.prev_action) == cma.START_ACTION and not np.any(single.h1)


def test_gradients_reach_every_parameter(params):
    rng = np.random.default_rng(6)
    b = 4
    obs = random_obs(jax.random.key(11), batch=(b,))
    tokens = jnp.stack([random_tokens(rng, n) for n in (4, 7, 9, 12)])
    k1, k2 = jax.random.split(jax.random.key(12))
    carry = cma.Carry(  # nonzero states, so the recurrent kernels get gradient in one step
        h1=0.5 * jax.random.normal(k1, (b, CONFIG.hidden_size)),
        h2=0.5 * jax.random.normal(k2, (b, CONFIG.hidden_size)),
        prev_action=jnp.array([0, 1, 2, 4], jnp.int32),
    )
    targets = jnp.array([0, 1, 2, 3])

    def loss(p):
        instr = jax.vmap(cma.encode_instruction, in_axes=(None, None, 0))(p, CONFIG, tokens)
        logits, _, aux = jax.vmap(cma.step, in_axes=(None, None, 0, 0, 0))(
            p, CONFIG, obs, instr, carry
        )
        ce = optax.softmax_cross_entropy_with_integer_labels(logits, targets).mean()
        return ce + jnp.mean((aux["progress"] - 0.3) ** 2)

    grads = jax.jit(jax.grad(loss))(params)
    groups = {
        "embedding",
        "instruction_lstm",
        "rgb_cnn",
        "depth_cnn",
        "rgb_linear",
        "depth_linear",
        "prev_action_embedding",
        "gru1",
        "attention",
        "compress",
        "gru2",
        "action_head",
        "progress_head",
    }
    assert set(grads) == groups
    for path, g in jax.tree_util.tree_leaves_with_path(grads):
        name = jax.tree_util.keystr(path)
        assert np.all(np.isfinite(g)), name
        assert np.abs(g).max() > 0, name


def test_step_compiles_once(params):
    @jax.jit
    @chex.assert_max_traces(n=1)
    def policy(params, obs, tokens, carry):
        return cma.apply(params, CONFIG, obs, tokens, carry)

    rng = np.random.default_rng(7)
    carry = cma.initial_carry(CONFIG)
    for k in range(3):
        logits, carry = policy(
            params, random_obs(jax.random.key(k)), random_tokens(rng, 3 + k), carry
        )
        carry = carry.replace(prev_action=jnp.int32(k))
    assert np.all(np.isfinite(logits))
    chex.clear_trace_counter()


def test_overfits_a_fixed_batch(params):
    """Adam on the cross-entropy of 8 fixed (obs, instruction) -> action examples.

    Example i pairs image i // 2 with instruction i % 4, and the targets differ within every pair
    of examples sharing an image or an instruction: a policy blind to either is at most 50% right.
    The image is learnt in ~20 steps, the instruction in 60-100 (it reaches GRU 2 only through
    attention), hence 120 steps; 16 of 16 seeds of params and data reached 100% so.
    """
    rng = np.random.default_rng(8)
    n, steps = 8, 120
    images = random_obs(jax.random.key(13), batch=(n // 2,))
    obs = jax.tree_util.tree_map(lambda x: x[np.arange(n) // 2], images)
    texts = jnp.stack([random_tokens(rng, int(k)) for k in rng.integers(3, L + 1, size=4)])
    tokens = texts[np.arange(n) % 4]
    targets = jnp.array([0, 1, 2, 3, 1, 0, 3, 2], jnp.int32)
    carries = jax.vmap(lambda _: cma.initial_carry(CONFIG))(jnp.arange(n))
    optimizer = optax.adam(2e-3)

    def predict(p):
        return jax.vmap(cma.apply, in_axes=(None, None, 0, 0, 0))(p, CONFIG, obs, tokens, carries)[
            0
        ]

    def loss(p):
        return optax.softmax_cross_entropy_with_integer_labels(predict(p), targets).mean()

    @jax.jit
    def train(p):
        def update(state, _):
            p, opt_state = state
            value, grads = jax.value_and_grad(loss)(p)
            updates, opt_state = optimizer.update(grads, opt_state, p)
            return (optax.apply_updates(p, updates), opt_state), value

        (p, _), losses = jax.lax.scan(update, (p, optimizer.init(p)), None, length=steps)
        return losses, jnp.mean(jnp.argmax(predict(p), -1) == targets)

    losses, accuracy = train(params)
    assert float(accuracy) >= 0.9, (float(losses[0]), float(losses[-1]), float(accuracy))
    assert float(losses[-1]) < 0.5 * float(losses[0])


def test_step_is_think_of_observe(params, step_fn, encode_fn):
    """The split step (`observe` then `think`) is the step, to the bit, and a teacher-forced
    replay that applies `observe` to all frames before its scan gives the scan-inside replay's
    logits and gradients (to float rounding: the convolutions run on another batch shape)."""
    import dataclasses

    from phinav_jax.training.trainer import cma_policy
    from phinav_jax.training.update import replay

    tokens = random_tokens(np.random.default_rng(3), 9)
    obs = random_obs(jax.random.key(4))
    instruction = encode_fn(params, CONFIG, tokens)
    carry = cma.initial_carry(CONFIG)
    logits, new_carry, aux = step_fn(params, CONFIG, obs, instruction, carry)
    split = jax.jit(lambda p, o: cma.think(p, CONFIG, cma.observe(p, CONFIG, o), instruction,
                                           carry))(params, obs)
    np.testing.assert_array_equal(split[0], logits)
    np.testing.assert_array_equal(split[1].h2, new_carry.h2)

    split_policy = cma_policy(CONFIG)
    scan_policy = dataclasses.replace(split_policy, observe=None, think=None)
    frames = random_obs(jax.random.key(5), (3, 7))  # [B=3, T=7, ...]
    batch_tokens = jnp.stack([random_tokens(np.random.default_rng(k), 5 + k) for k in range(3)])
    actions = jnp.asarray(np.random.default_rng(6).integers(0, 4, (3, 7)), jnp.int32)

    def loss(p, policy):
        out, _ = jax.vmap(lambda o, t, a: replay(policy, p, o, t, a))(frames, batch_tokens,
                                                                        actions)
        return jnp.mean(jax.nn.log_softmax(out)[..., 1]), out

    (l1, out1), g1 = jax.jit(jax.value_and_grad(lambda p: loss(p, split_policy), has_aux=True))(
        params)
    (l2, out2), g2 = jax.jit(jax.value_and_grad(lambda p: loss(p, scan_policy), has_aux=True))(
        params)
    assert out1.shape == (3, 7, cma.NUM_ACTIONS)
    np.testing.assert_allclose(out1, out2, rtol=1e-5, atol=1e-6)
    for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g2)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


def test_bfloat16_compute_keeps_float32_params_and_the_loss_curve(params):
    """`dtype="bfloat16"`: the same float32 parameter tree, float32 logits and carry, and 30
    Adam steps on 8 fixed examples give a loss curve within 0.05 of float32's at every step
    (measured on CPU: at most 0.007 apart; both fall by more than 40%)."""
    bf16 = dataclasses.replace(CONFIG, dtype="bfloat16")
    assert jax.tree.structure(cma.init(bf16, jax.random.key(0), (SIZE, SIZE))) == \
        jax.tree.structure(params)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(
        cma.init(bf16, jax.random.key(0), (SIZE, SIZE))))
    rng = np.random.default_rng(8)
    n, steps = 8, 30
    obs = jax.tree_util.tree_map(lambda x: x[np.arange(n) // 2],
                                 random_obs(jax.random.key(13), batch=(n // 2,)))
    texts = jnp.stack([random_tokens(rng, int(k)) for k in rng.integers(3, L + 1, size=4)])
    tokens = texts[np.arange(n) % 4]
    targets = jnp.array([0, 1, 2, 3, 1, 0, 3, 2], jnp.int32)
    carries = jax.vmap(lambda _: cma.initial_carry(CONFIG))(jnp.arange(n))
    optimizer = optax.adam(2e-3)

    def curve(config):
        def loss(p):
            logits, carry = jax.vmap(cma.apply, in_axes=(None, None, 0, 0, 0))(
                p, config, obs, tokens, carries)
            assert logits.dtype == carry.h2.dtype == jnp.float32
            return optax.softmax_cross_entropy_with_integer_labels(logits, targets).mean()

        def update(state, _):
            p, opt_state = state
            value, grads = jax.value_and_grad(loss)(p)
            updates, opt_state = optimizer.update(grads, opt_state, p)
            return (optax.apply_updates(p, updates), opt_state), value

        return jax.jit(lambda p: jax.lax.scan(update, (p, optimizer.init(p)), None,
                                              length=steps)[1])(params)

    one = jax.tree_util.tree_map(lambda x: x[0], obs)
    program = str(jax.make_jaxpr(lambda p: cma.apply(p, bf16, one, tokens[0],
                                                     cma.initial_carry(bf16)))(params))
    assert "conv_general_dilated" in program and "bf16[" in program  # computes in bfloat16
    f32, b16 = np.asarray(curve(CONFIG)), np.asarray(curve(bf16))
    print("float32 ", np.round(f32, 3).tolist(), "\nbfloat16", np.round(b16, 3).tolist(),
          "\nmax |diff|", np.abs(f32 - b16).max())
    assert np.abs(f32 - b16).max() < 0.05, np.abs(f32 - b16).max()
    assert f32[-1] < 0.6 * f32[0] and b16[-1] < 0.6 * b16[0]


def test_an_unknown_dtype_is_refused():
    with pytest.raises(ValueError, match="policy.dtype='float16': expected one of float32, "
                                         "bfloat16"):
        cma.CMAConfig.tiny(vocab_size=50).__class__(dtype="float16")


def reference_step(params, obs, tokens, carry):
    """VLN-CE's CMA step computed the plain way, everything inside the step: the text keys
    and the cells' keys and values from the step's own frame and instruction, written from the
    parameter tree with flax's layers (the module hoists them out of the step)."""
    import flax.linen as nn

    def dense(name, x, sub=None):
        p = params[name] if sub is None else params[name][sub]
        return nn.Dense(p["kernel"].shape[-1]).apply({"params": p}, x)

    def gru(name, h, x):
        return nn.GRUCell(CONFIG.hidden_size).apply({"params": params[name]}, h, x)[0]

    def attend(q, k, v, mask=None):
        logits = k @ q / np.sqrt(q.shape[-1])
        logits = logits if mask is None else jnp.where(mask, logits, -1e9)
        return jax.nn.softmax(logits) @ v

    text = cma.encode_instruction(params, CONFIG, tokens)  # the LSTM's features and mask
    def conv(name, x, channels):
        return cma.ConvEncoder(channels, CONFIG.kernel_sizes, CONFIG.strides).apply(
            {"params": params[name]}, x)

    rgb = conv("rgb_cnn", obs["rgb"].astype(jnp.float32) / 255.0, CONFIG.rgb_channels)
    depth = conv("depth_cnn", jnp.clip(obs["depth"] / cma.MAX_DEPTH, 0, 1)[..., None],
                 CONFIG.depth_channels)
    rgb, depth = rgb.reshape(-1, rgb.shape[-1]), depth.reshape(-1, depth.shape[-1])
    prev = params["prev_action_embedding"]["embedding"][carry.prev_action]
    h1 = gru("gru1", carry.h1, jnp.concatenate([nn.relu(dense("rgb_linear", rgb.mean(0))),
                                                 nn.relu(dense("depth_linear", depth.reshape(-1))),
                                                 prev]))
    d = CONFIG.hidden_size // 2
    att_text = attend(dense("attention", h1, "state_q"),
                      dense("attention", text.features, "text_k"), text.features, text.mask)
    q = dense("attention", att_text, "text_q")
    rkv, dkv = dense("attention", rgb, "rgb_kv"), dense("attention", depth, "depth_kv")
    att_rgb, att_depth = attend(q, rkv[:, :d], rkv[:, d:]), attend(q, dkv[:, :d], dkv[:, d:])
    x = jnp.concatenate([h1, att_text, att_rgb, att_depth, prev])
    h2 = gru("gru2", carry.h2, nn.relu(dense("compress", x)))
    return dense("action_head", h2), h1, h2


def test_the_hoisted_step_equals_the_step_computed_in_place(params, step_fn, encode_fn):
    """The text keys (once per episode) and the cells' keys, values and GRU 1 inputs (once per
    frame, in `observe`) are hoisted out of the recurrent step: over three steps of one episode
    the logits and both GRU states equal a step that computes all of them itself."""
    tokens = random_tokens(np.random.default_rng(5), 9)
    instruction = encode_fn(params, CONFIG, tokens)
    assert instruction.keys.shape == (L, CONFIG.hidden_size // 2)
    carry = ref = cma.initial_carry(CONFIG)
    for t in range(3):
        obs = random_obs(jax.random.key(10 + t))
        logits, carry, _ = step_fn(params, CONFIG, obs, instruction, carry)
        ref_logits, h1, h2 = jax.jit(reference_step)(params, obs, tokens, ref)
        np.testing.assert_allclose(logits, ref_logits, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(carry.h1, h1, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(carry.h2, h2, rtol=1e-5, atol=1e-6)
        carry = carry.replace(prev_action=jnp.int32(t % 4))
        ref = cma.Carry(h1=h1, h2=h2, prev_action=jnp.int32(t % 4))
