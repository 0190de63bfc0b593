"""Loaded in every Ray worker of test_ray_backend (its worker_process_setup_hook): the first training
that calls fit again after training (a checkpoint and a validated candidate on disk) kills its worker,
once per marker file, as a preempted machine would."""

import os

import beacon_rl.experiments.reproduce  # noqa: F401  (the stages' module: workers start warm)
from beacon_rl.trainers.diffusion_trainer import DiffusionTrainer


def kill_once_mid_training():
    marker, fit = os.environ["BEACON_TEST_KILL_MARKER"], DiffusionTrainer.fit

    def fit_or_die(self, *args, **kwargs):
        if self.step > 0:
            try:
                fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:  # killed before: train on
                return fit(self, *args, **kwargs)
            os.write(fd, str(os.getpid()).encode())
            os.close(fd)
            os._exit(1)
        return fit(self, *args, **kwargs)

    DiffusionTrainer.fit = fit_or_die
