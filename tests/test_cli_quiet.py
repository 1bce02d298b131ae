"""The command line drops Lightning's output that says nothing about a radocc run, and nothing else."""
import logging
import warnings

from lightning.pytorch.utilities.rank_zero import rank_zero_info

from radocc._runtime import quiet_lightning


def test_quiet_lightning_drops_the_tip_and_the_two_known_warnings_only(caplog):
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        quiet_lightning()
        with caplog.at_level(logging.INFO, logger="lightning.pytorch.utilities.rank_zero"):
            rank_zero_info("💡 Tip: For seamless cloud logging and experiment tracking, try installing litlogger")
            rank_zero_info("GPU available: False, used: False")
        warnings.warn("Checkpoint directory /tmp/run exists and is not empty.")
        warnings.warn("`isinstance(treespec, LeafSpec)` is deprecated, use something else", DeprecationWarning)
        warnings.warn("a warning about the user's own data")
    assert [r.getMessage() for r in caplog.records] == ["GPU available: False, used: False"]
    assert [str(w.message) for w in seen] == ["a warning about the user's own data"]
