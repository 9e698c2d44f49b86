"""What the command lines (train.py, model.py, plot_progress.py) share: one-line usage errors."""

import argparse


class OneLineErrorParser(argparse.ArgumentParser):
    """argparse, but a mistake is one line that points at --help instead of the whole usage; exit status 2."""

    def error(self, message):
        self.exit(2, "error: %s (see python %s --help)\n" % (message, self.prog))
