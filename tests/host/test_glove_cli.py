"""glove monitor and the demo on the glove twin (real firmware on emulated sensors)."""

import io
import json

from glovity.cli.glove import monitor, render_table
from glovity.cli.main import main
from glovity.devices.glove.link import GloveLink, GloveLinkConfig
from glovity.devices.glove.twin import GloveTwin


def test_monitor_json_prints_one_decoded_state_per_line(capsys):
    assert main(["glove", "monitor", "--twin", "--json", "--duration-s", "1.0"]) == 0
    lines = [json.loads(l) for l in capsys.readouterr().out.splitlines() if l.strip()]
    assert len(lines) >= 50  # 100 Hz twin for a second
    seqs = [l["seq"] for l in lines]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    first = lines[-1]
    assert set(first["bend_deg"]) == {"index", "middle", "ring", "little"}
    assert all(first["imu_ok"].values())
    assert 0.0 <= first["thumb_rot_drift_deg"] <= 180.0  # STATE's thumb_rot_drift, decoded


def test_monitor_table_shows_state_and_link_stats():
    twin = GloveTwin()
    port = twin.start()
    try:
        with GloveLink(GloveLinkConfig(port=port)) as link:
            out = io.StringIO()
            stats = monitor(link, 0.5, False, out=out)
            table = render_table(link.latest(), stats)
    finally:
        twin.stop()
    assert "\x1b[H\x1b[2J" in out.getvalue()  # refreshing screen
    assert "rate" in table and "pinch" in table and "hand:ok" in table and port in table
    assert "drift <=" in table  # the thumb-rotation drift bound from STATE
    assert stats["drops"] == 0


def test_glove_only_demo_runs_on_the_twin_and_reports_zero_drops(capsys):
    from glovity import demo

    assert demo.main(["--glove-only", "--duration-s", "1.5", "--json"]) == 0
    out = capsys.readouterr().out
    assert "summary" in out and "drops       0" in out


def test_rig_demo_drives_both_paths_on_the_twins_and_leaves_them_safe(capsys):
    from glovity import demo

    assert demo.main(["--duration-s", "3", "--json"]) == 0
    out = capsys.readouterr().out
    rows = [json.loads(l) for l in out.splitlines() if l.startswith("{")]
    assert rows
    last = rows[-1]
    assert last["glove"]["drops"] == 0 and last["glove"]["states"] > 100
    assert last["hand"]["writes"] > 50 and last["hand"]["fault"] is None
    assert last["wrench"]["samples"] > 100 and last["wrench"]["fault"] is None
    assert "hardware left safe" in out
