"""An interrupted run, for the checkpoint tests: an exception no code of the suite catches,
raised from an episode callback after a given number of episodes."""


class Interrupted(Exception):
    pass


def raise_after(episodes: int):
    """An ``on_episode`` callback (job, record, diagnostics, rate) that raises
    :class:`Interrupted` at the ``episodes``-th episode it sees."""
    seen = []

    def on_episode(job, record, diagnostics, rate):
        seen.append(job)
        if len(seen) == episodes:
            raise Interrupted

    return on_episode
