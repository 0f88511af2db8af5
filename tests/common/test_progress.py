import io

from common.progress import progress_bar


def test_a_bar_in_a_log_writes_whole_lines():
    log = io.StringIO()  # not a terminal
    with progress_bar(total=4, desc="work", file=log, mininterval=0) as bar:
        for _ in range(4):
            bar.update()
    text = log.getvalue()
    assert "\r" not in text and "\x1b" not in text  # no redraws, no cursor moves
    lines = text.splitlines()
    assert lines[0].startswith("work:   0%") and lines[-1].startswith("work: 100%") and "4/4" in lines[-1]


def test_a_bar_in_a_log_keeps_to_its_interval():
    log = io.StringIO()
    with progress_bar(total=1000, desc="work", file=log, mininterval=3600) as bar:
        for _ in range(1000):
            bar.update()
            bar.set_postfix_str("shard")  # an explicit refresh, too
    assert len(log.getvalue().splitlines()) == 2  # the first line and the last


def test_a_disabled_bar_in_a_log_writes_nothing():
    log = io.StringIO()
    with progress_bar(total=3, file=log, disable=True) as bar:
        bar.set_postfix_str("shard")
        bar.update(3)
    assert log.getvalue() == ""
