"""What a job is: the jobs a generation is split into, the seed of a job's candidate, and how a failure names it."""

from mpi import protocol
from training.evolution import EVAL_STREAM, TRAIN_STREAM, episode_job_seed, model_module


BATCH_LIMIT_VARIABLE = "TRAIN_TEST_BATCH_LIMIT"  # tests: at most this many candidates a message


def plan_jobs(settings, evolution):
    """The jobs of the next generation: every candidate, then the mean's evaluation when due
    (the dispatcher cuts them into as many messages as it needs)."""
    generation = evolution.generation
    digest = evolution.state_digest()
    jobs = [protocol.Job(generation, 0, settings.popsize, settings.num_episode, False, evolution.episode_cap,
                             digest)]
    if settings.eval_steps and generation % settings.eval_steps == settings.eval_steps - 1:
        jobs.append(evaluation_job(settings, generation, digest))
    return jobs


def evaluation_job(settings, generation, digest):
    """--eval_episodes fresh episodes of the distribution mean, seeded by the generation it is evaluated at."""
    return protocol.Job(generation, 0, settings.eval_episodes, 1, True, -1, digest)


def training_seed_row(settings, optimizer, index):
    """The row whose episode seeds candidate row `index` plays: its own, its mirrored pair's first row
    (--paired_seeds: the two sides of a pair differ by their parameters only), or row 0 for all (--common_seeds)."""
    if settings.common_seeds:
        return 0
    return optimizer.mirror_row(index) if settings.paired_seeds else index


def candidate_seed(settings, optimizer, job, index):
    """The seed of candidate (or evaluation episode) `index` of `job`: from the run seed, the stream, the
    generation and the index (its seed row) only, so the batch it travels in and the worker that plays it never
    matter. `optimizer`: the run's, or any replica of it (the layout of its mirrored rows never changes)."""
    if job.evaluation:
        return episode_job_seed(settings.seed_start, EVAL_STREAM, job.generation, index)
    return episode_job_seed(settings.seed_start, TRAIN_STREAM, job.generation,
                            training_seed_row(settings, optimizer, index))


def describe_job(settings, optimizer, job):
    """`bullet_ant, generation 4, candidate 7, episode seed 123` (`candidates 4-7, episode seeds ...` for a
    batch): what a failure message names."""
    seeds = [model_module().episode_seed(candidate_seed(settings, optimizer, job, index), episode)
             for index in range(job.index, job.index + job.count) for episode in range(job.num_episode)]
    kind = "evaluation episode" if job.evaluation else "candidate"
    which = ("%s %d" % (kind, job.index) if job.count == 1 else
             "%ss %d-%d" % (kind, job.index, job.index + job.count - 1))
    return "%s, generation %d, %s, episode seed%s %s" % (settings.game, job.generation, which,
                                                          "s" if len(seeds) > 1 else "", ", ".join(map(str, seeds)))
