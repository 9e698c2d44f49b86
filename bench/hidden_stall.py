"""Why a hidden layer stalls a search: how a population of sigma-perturbations of one parameter vector acts.

    python bench/hidden_stall.py bullet_hopper FILE.json [--sigma 0.04] [--pairs 32] [--seed 0]
    python bench/hidden_stall.py bullet_hopper --hidden 16 --init_gain 1 --normalization FILE.json

FILE.json is a parameter file train.py wrote (its network and observation normalization are used); without
one, the search's start for --hidden/--init_gain/--readout_gain (config.Game.starting_params, the run seed's draw)
is taken, with the normalization of --normalization FILE.json (or raw observations). Prints, for that vector:

- the mean policy's training episode (seed 0's first job): its length and its training fitness (the reward
  without the alive bonus);
- over the states of that episode: the share of action values beyond the env's clip at |a| = 1, the rms
  hidden pre-activation and the share of hidden units with |pre-activation| > 2 (tanh's flat part);
- how much shorter the features the output layer reads are than the observations (train.py's
  --match_linear_step multiplies sigma and the learning rate by that);
- per layer (and for every parameter at once): the rms change of the action vector, over those states, when
  that layer's parameters alone move by N(0, sigma^2) each: how much each layer's noise moves the policy
  (--hidden_sigma: the hidden layers' parameters move by that sigma instead, here and below);
- for the population of 2 x pairs mirrored candidates (every parameter perturbed, as pepg samples them):
  the spread of their training fitness and of their episode lengths, and how many pairs differ at all;
- the mean's own fitness spread over as many episode seeds (the noise the candidates' own seeds add);
- pepg's gradient estimate from --estimates independent populations (ranks, each candidate its own seed):
  the mean cosine between two of them (about 0 when the mean's steps are a random walk), and per layer the
  share of the estimate's squared length and the cosine of the estimates' parts in that layer.
"""

import argparse
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import config  # noqa: E402
import model  # noqa: E402


def hidden_pre_activations(policy, states, t):
    """Each hidden layer's pre-activations over the states, shape (states, units)."""
    rows = policy.observation_normalization.apply(states) if policy.observation_normalization is not None else states
    if policy.has_time_input:
        rows = np.concatenate([rows, (np.asarray(t, dtype=np.float64) / policy.time_factor)[:, None]], axis=1)
    result = []
    h = rows
    for weights, bias, _, activation in policy.layers[:-1]:
        pre = h @ weights + bias
        result.append(pre)
        h = activation(pre)
    return result


def episode(policy, env, seed, max_len=-1, alive_bonus=0.0):
    """One deterministic training-like episode: (states, fitness, steps)."""
    states = []
    obs, _ = env.reset(seed=model.episode_seed(seed, 0))
    total, t = 0.0, 0
    while True:
        states.append(np.array(obs, dtype=np.float64))
        obs, reward, terminated, truncated, _ = env.step(policy.get_action(obs, t, deterministic=True))
        total += float(reward) - alive_bonus
        t += 1
        if terminated or truncated or t == max_len:
            return np.array(states), total, t


def layer_slices(game):
    starts = np.cumsum((0,) + game.layer_param_counts)
    return [slice(int(a), int(b)) for a, b in zip(starts[:-1], starts[1:])]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("game")
    parser.add_argument("file", nargs="?")
    parser.add_argument("--hidden", type=int, nargs="*", help="hidden sizes of the start (without FILE)")
    parser.add_argument("--init_gain", type=float, default=0.0)
    parser.add_argument("--readout_gain", type=float,
                        help="the output layer's gain in the start (default: --init_gain)")
    parser.add_argument("--normalization", help="a file whose observation normalization the start is shown")
    parser.add_argument("--sigma", type=float, default=0.04)
    parser.add_argument("--hidden_sigma", type=float, help="the hidden layers' sigma (default: --sigma)")
    parser.add_argument("--match_linear_step", action="store_true",
                        help="multiply the sigmas by the features' shortness, as train.py's --match_linear_step")
    parser.add_argument("--pairs", type=int, default=32)
    parser.add_argument("--draws", type=int, default=20, help="perturbations per layer for the action changes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--estimates", type=int, default=8, help="independent populations for pepg's step")
    args = parser.parse_args(argv)

    game = config.get_game(args.game)
    normalization = None
    if args.file:
        loaded = model.load_param_file(args.file, game)
        game, params, normalization = loaded.game, loaded.params, loaded.observation_normalization
    else:
        game = config.with_network(game, hidden=tuple(args.hidden or ()))
        from training.evolution import START_STREAM
        from training.evolution import episode_job_seed
        params = game.starting_params(args.init_gain, np.random.default_rng(episode_job_seed(args.seed, START_STREAM,
                                                                                             0, 0)), args.readout_gain)
        if args.normalization:
            normalization = model.load_param_file(args.normalization, config.get_game(args.game)).observation_normalization
    policy = model.make_model(game)
    policy.set_observation_normalization(normalization)
    env = model.make_env(game)
    bonus = game.alive_bonus

    policy.set_model_params(params)
    states, fitness, steps = episode(policy, env, args.seed, alive_bonus=bonus)
    t = np.arange(len(states))
    outputs = policy.forward(states, t, deterministic=True)
    print(game.summary())
    print("mean policy: training episode of %d steps, fitness %.2f; |params| %.3f" % (steps, fitness,
                                                                                     np.linalg.norm(params)))
    print("actions: rms %.3f, share beyond |a| > 1 (clipped by the env): %.3f"
          % (np.sqrt(np.mean(outputs ** 2)), np.mean(np.abs(outputs) > 1)))
    for index, pre in enumerate(hidden_pre_activations(policy, states, t)):
        print("hidden layer %d: rms pre-activation %.3f, share |pre| > 2: %.3f" % (
            index + 1, np.sqrt(np.mean(pre ** 2)), np.mean(np.abs(pre) > 2)))
    if normalization is not None:
        rows = normalization.apply(states)
        print("normalised inputs over the episode: rms %.3f, max |x| %.2f" % (np.sqrt(np.mean(rows ** 2)),
                                                                           np.abs(rows).max()))

    from training.evolution import feature_length_scale
    scale = feature_length_scale(game, params, args.seed)
    print("features the output layer reads, on unit-variance observations: %.3g times shorter than the "
          "observations (--match_linear_step's multiplier)%s" % (scale, ", used below" if args.match_linear_step
                                                                  else ""))
    rng = np.random.default_rng(12345)
    slices = layer_slices(game)
    sigmas = np.full(params.size, args.sigma)  # each parameter's sigma, as pepg keeps one per parameter
    if args.hidden_sigma is not None:
        sigmas[:slices[-1].start] = args.hidden_sigma
    if args.match_linear_step:
        sigmas *= scale
    names = ["hidden %d" % (i + 1) for i in range(len(slices) - 1)] + ["output"]
    shown = "%g" % args.sigma if args.hidden_sigma is None else "%g (hidden layers %g)" % (args.sigma, args.hidden_sigma)
    print("action change (rms over the episode's states of |a(p + d) - a(p)|) for d ~ N(0, sigma^2), sigma %s, on:"
          % shown)
    for name, part in list(zip(names, slices)) + [("every parameter", slice(None))]:
        changes = []
        for _ in range(args.draws):
            moved = params.copy()
            moved[part] += rng.standard_normal(moved[part].shape) * sigmas[part]
            policy.set_model_params(moved)
            changes.append(np.sqrt(np.mean(np.sum((policy.forward(states, t, deterministic=True) - outputs) ** 2,
                                                  axis=1))))
        count = part.stop - part.start if part.stop is not None else params.size
        print("  %-16s (%4d parameters): %.4f" % (name, count, float(np.mean(changes))))

    fitnesses, lengths = [], []
    noise = rng.standard_normal((args.pairs, params.size)) * sigmas
    for sign in (1, -1):
        for row in noise:
            policy.set_model_params(params + sign * row)
            _, f, n = episode(policy, env, args.seed, alive_bonus=bonus)
            fitnesses.append(f)
            lengths.append(n)
    fitnesses, lengths = np.array(fitnesses), np.array(lengths)
    differences = np.abs(fitnesses[:args.pairs] - fitnesses[args.pairs:])
    print("population of %d (sigma %s, every parameter perturbed), one episode each: fitness mean %.2f std %.2f "
          "(min %.2f max %.2f); steps mean %.1f std %.1f; |f+ - f-| median %.3f, pairs that differ by > 0.01: %d"
          % (fitnesses.size, shown, fitnesses.mean(), fitnesses.std(), fitnesses.min(), fitnesses.max(),
             lengths.mean(), lengths.std(), float(np.median(differences)), int(np.sum(differences > 0.01))))

    # The step pepg takes from such populations (ranks centred in [-0.5, 0.5], each candidate its own
    # episode seed, as in training): how alike independent estimates are, and where their length goes.
    seeds_fitness = []
    policy.set_model_params(params)
    for index in range(args.pairs):
        seeds_fitness.append(episode(policy, env, 10_000 + index, alive_bonus=bonus)[1])
    print("the mean itself on %d episode seeds: fitness std %.3f (the population's spread on one seed: %.3f)"
          % (args.pairs, float(np.std(seeds_fitness)), fitnesses.std()))
    import es
    estimates = []
    for estimate in range(args.estimates):
        noise = rng.standard_normal((args.pairs, params.size)) * sigmas
        scores = []
        for sign in (1, -1):
            for index, row in enumerate(noise):
                policy.set_model_params(params + sign * row)
                scores.append(episode(policy, env, 100_000 * (estimate + 1) + index + (sign < 0) * args.pairs,
                                      alive_bonus=bonus)[1])
        ranks = es.centered_ranks(np.array(scores))
        estimates.append((ranks[:args.pairs] - ranks[args.pairs:]) @ noise / (2 * args.pairs))
    cosines = [float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))
               for i, a in enumerate(estimates) for b in estimates[i + 1:]]
    print("pepg's step from %d independent populations: mean cosine between two of them %.3f (0: a random walk)"
          % (args.estimates, float(np.mean(cosines))))
    for name, part in zip(names, slices):
        share = np.mean([np.sum(e[part] ** 2) / np.sum(e ** 2) for e in estimates])
        layer_cosine = np.mean([float(a[part] @ b[part] / np.linalg.norm(a[part]) / np.linalg.norm(b[part]))
                                for i, a in enumerate(estimates) for b in estimates[i + 1:]])
        print("  %-8s share of the step's squared length %.3f (of the parameters: %.3f); mean cosine between two "
              "estimates' parts here %.3f (1/sqrt(parameters) = %.3f)"
              % (name, share, (part.stop - part.start) / params.size, layer_cosine,
                 1 / np.sqrt(part.stop - part.start)))
    env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
