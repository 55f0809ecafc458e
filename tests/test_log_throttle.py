"""node_support/log_throttle.py: warnings throttled per call site or kind, not per node."""

from ibvs_ilqg_ros.node_support.log_throttle import WarnThrottle


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class Logger:
    def __init__(self) -> None:
        self.lines: list[str] = []

    def warning(self, text: str) -> None:
        self.lines.append(text)


def make(period=2.0):
    clock, logger = Clock(), Logger()
    return WarnThrottle(lambda: logger, period, clock), clock, logger


def test_each_call_site_has_its_own_throttle():
    w, clock, log = make()

    def warn_via_helper(text):  # a node's _warn(text): the kind is the helper's caller
        w.warn(text, depth=2)

    def cycle():
        warn_via_helper('plan leaves the image')
        warn_via_helper('feature stale')

    for _ in range(3):
        cycle()
    # one helper, two call sites: both reported once, repeats throttled
    assert log.lines == ['plan leaves the image', 'feature stale']
    clock.t = 2.5
    cycle()
    assert log.lines[2:] == [
        'plan leaves the image (2 more since the last)',
        'feature stale (2 more since the last)',
    ]


def test_named_kinds_and_a_period_read_at_each_call():
    period = [1.0]
    logger = Logger()
    clock = Clock()
    w = WarnThrottle(lambda: logger, lambda: period[0], clock)
    assert w.warn('a', 'camera_info') and not w.warn('a again', 'camera_info')
    assert w.warn('b', 'image')
    clock.t = 0.5
    period[0] = 0.25
    assert w.warn('a later', 'camera_info')  # the shorter period applies at once
    assert logger.lines == ['a', 'b', 'a later (1 more since the last)']


def test_a_status_is_due_at_once_on_a_change_and_once_per_period_unchanged():
    from ibvs_ilqg_ros.node_support.log_throttle import ChangeThrottle

    t = [0.0]
    due = ChangeThrottle(lambda: 0.5, clock=lambda: t[0])
    assert due.due(('OK', 'controlling')) and not due.due(('OK', 'controlling'))
    assert due.due(('WARN', 'holding'))  # a change: at once
    t[0] = 0.4
    assert not due.due(('WARN', 'holding'))
    t[0] = 0.6
    assert due.due(('WARN', 'holding')) and due.last == (0.6, ('WARN', 'holding'))
