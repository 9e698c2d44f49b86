"""Bytes a worker receives per generation, for each optimizer, at n = 100 and n = 10000 parameters.

    python bench/traffic.py            # launches itself under mpiexec with 3 ranks (2 workers)
    python bench/traffic.py --sizes 10 1000 --generations 2
    python bench/traffic.py --observation_size 28     # with observation normalisation (the ant's 28 values)

It drives the trainer's own pieces (training.evolution.Evolution, training.jobs.plan_jobs, training.dispatcher.JobDispatcher and
mpi.protocol.Channel) with a sphere fitness in place of rollouts, so the counts are the real
pickled messages of a run: the Jobs a worker is handed and the Conclude that ends each
generation. The one-off Start message (the optimizer's whole state) is reported separately.
With --observation_size K each Result carries a worker's observation statistics of K values and
each Conclude their sum, as in a run with --obs_norm; the bytes a worker sends are shown too.
"""

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import mpi.launch  # noqa: E402
import mpi.protocol  # noqa: E402
import training.dispatcher  # noqa: E402
import training.evolution  # noqa: E402
import training.jobs  # noqa: E402
import training.settings  # noqa: E402


POPSIZE = 32


def parse_args():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 10000], help="parameter counts")
    parser.add_argument("--generations", type=int, default=5)
    parser.add_argument("--observation_size", type=int, default=0, help="normalise observations of this size (0: off)")
    return parser.parse_args()


def settings_for(optimizer_name):
    return training.settings.Settings(game="sphere", optimizer=optimizer_name, num_worker=2, num_worker_trial=POPSIZE // 2,
                          eval_steps=10**9)


def master(channel, args):
    import numpy as np

    import es
    print("%-8s %8s %14s %18s %16s %18s" % ("optimizer", "params", "start bytes", "bytes/generation", "per parameter",
                                           "sent/generation"))
    worker_ranks = range(1, channel.size)
    for optimizer_name in es.OPTIMIZER_NAMES:
        for num_params in args.sizes:
            settings = settings_for(optimizer_name)
            evolution = training.evolution.Evolution(es.make_optimizer(optimizer_name, num_params, POPSIZE, seed=1),
                                        args.observation_size or None)
            for rank in worker_ranks:
                channel.send(mpi.protocol.Start(settings, evolution.state()), rank)
            dispatcher = training.dispatcher.JobDispatcher(channel, worker_ranks, settings, evolution.optimizer)
            for _ in range(args.generations):
                dispatcher.start(training.jobs.plan_jobs(settings, evolution), None)
                outcome = training.dispatcher.summarise(settings, dispatcher.finish(lambda: False))
                conclude = mpi.protocol.Conclude(evolution.generation, outcome.fitness, None, -1,
                                                 outcome.observation_stats)
                for rank in worker_ranks:
                    channel.send(conclude, rank)
                evolution.conclude(outcome.fitness, None, -1, False, outcome.observation_stats)
            counts = []
            for rank in worker_ranks:
                channel.send(mpi.protocol.Stop("next"), rank)
            for _ in worker_ranks:
                _, message = channel.receive()
                counts.append(message)
            start_bytes = float(np.mean([count[0] for count in counts]))
            per_generation = float(np.mean([count[1] for count in counts])) / args.generations
            sent_per_generation = float(np.mean([count[2] for count in counts])) / args.generations
            print("%-8s %8d %14.0f %18.0f %16.4f %18.0f" % (optimizer_name, num_params, start_bytes, per_generation,
                                                            per_generation / num_params, sent_per_generation),
                  flush=True)
    for rank in worker_ranks:
        channel.send(None, rank)
    channel.flush()


def worker(channel, args):
    import pickle

    import numpy as np

    import es
    import model
    while True:
        _, start = channel.receive(0)
        if start is None:
            channel.flush()
            return
        start_bytes = channel.bytes_received
        bytes_sent = 0
        state = start.evolution_state  # taken into a twin built alike, as train.py's workers do
        evolution = training.evolution.Evolution(es.make_optimizer(start.settings.optimizer, state["param_count"], POPSIZE, seed=1),
                                    args.observation_size or None)
        evolution.take_state(state, args.observation_size)
        while True:
            _, message = channel.receive(0)
            if isinstance(message, mpi.protocol.Stop):
                break
            if isinstance(message, mpi.protocol.Heartbeat):  # the master's "I am here" to a waiting worker:
                channel.bytes_received -= len(pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL))  # not counted
                continue
            if isinstance(message, mpi.protocol.Conclude):
                evolution.conclude(message.fitness, None, -1, False, message.observation_stats)
                continue
            assert evolution.state_digest() == message.state_digest
            fitness, stats = [], []
            for index in range(message.index, message.index + message.count):
                params = evolution.params_for(message, index)
                fitness.append((-float(np.sum((params - 0.5) ** 2)),))
                if args.observation_size:
                    stats.append(model.ObservationStats(args.observation_size))
                    stats[-1].add_episode(np.random.default_rng(index).normal(size=(100, args.observation_size)))
            result = mpi.protocol.Result(message.generation, message.index, False, tuple(fitness),
                                         (1,) * message.count, 0.0, 0.0, tuple(stats) if stats else None)
            bytes_sent += len(pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL))
            channel.send(result, 0)
        generation_bytes = channel.bytes_received - start_bytes
        channel.send((start_bytes, generation_bytes, bytes_sent), 0)
        channel.bytes_received = 0


def main():
    args = parse_args()
    if mpi.launch.needs_launch():
        return mpi.launch.run_under_mpiexec(3, [sys.executable, os.path.abspath(__file__)] + sys.argv[1:])
    from mpi4py import MPI

    channel = mpi.protocol.Channel(MPI.COMM_WORLD)
    try:
        (master if channel.rank == 0 else worker)(channel, args)
    except BaseException:  # one rank failing must not leave the others waiting
        import traceback

        traceback.print_exc()
        MPI.COMM_WORLD.Abort(1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
