"""The Foxglove layout of the live view (``layouts/inverter.json``), for one or more namespaces.

Built with the SDK's layout classes (``foxglove.layouts``, plain data, no server). Every
panel refers to a topic that the view serves live *and* the recorder records (the suite's
topics, ``/diagnostics`` and the view's derived ones), so the same layout opens a running suite and a bag.
One namespace: one page; several (a fleet): one tab per namespace; a fleet on a feeder
(``feeder_topic``, the grid node's ``BusVoltages``) also a ``feeder`` tab: every bus's
voltage at the last solve against its index, the lowest and highest bus with the band over
time, and the table of buses.

``python -m inv_view.layout [NS ...] > file.json`` writes it; the shipped file is
``build_layout(['/inverter'])`` (a test checks they agree).
"""

from __future__ import annotations

import argparse
import json
import re
import sys

from inv_ros import topics

from inv_view import view_topics

__all__ = ['build_layout', 'layout_json', 'layout_topics', 'main']


def _page(ns: str):
    import foxglove.layouts as fl

    def t(rel):
        return topics.qualified(ns, rel)
    env = t(view_topics.U_ENVELOPE)
    reg = t(view_topics.REGION)

    def s(value, label, color=None, style=None, x=None):
        return fl.PlotSeries(value=value, label=label, color=color, line_style=style,
                             enabled=True, timestamp_method='receiveTime', x_value_path=x)

    u_plot = fl.PlotPanel(title='U with its limits (V)', config=fl.PlotConfig(
        paths=[s(f'{t(topics.TRUTH)}.u_mag', 'U applied (1 kHz)', '#1f77b4'),
               s(f'{env}.u_hi', 'U window max', '#9467bd', 'dotted'),
               s(f'{env}.u_lo', 'U window min', '#9467bd', 'dotted'),
               s(f'{env}.u_pred_hi', 'certified worst case, high', '#2ca02c', 'dashed'),
               s(f'{env}.u_pred_lo', 'certified worst case, low', '#2ca02c', 'dashed'),
               s(f'{env}.u_max', 'u_max', '#d62728', 'dashed'),
               s(f'{env}.u_min', 'u_min', '#d62728', 'dashed')],
        y_axis_label='U (V)', x_axis_label='time (s)', show_legend=True,
        legend_display='left', x_axis_val='timestamp'))
    vg_plot = fl.PlotPanel(title='V_G with its bounds (V)', config=fl.PlotConfig(
        paths=[s(f'{t(topics.MEASUREMENT)}.vg', 'V_G measured', '#8c564b'),
               s(f'{env}.vg_max', 'vg_max', '#7f7f7f', 'dashed'),
               s(f'{env}.vg_min', 'vg_min', '#7f7f7f', 'dashed')],
        y_axis_label='V_G (V)', x_axis_label='time (s)', show_legend=True,
        legend_display='left', x_axis_val='timestamp'))
    pq_plot = fl.PlotPanel(title='P (W), Q (var) and the setpoint in force', config=fl.PlotConfig(
        paths=[s(f'{t(topics.MEASUREMENT)}.p', 'P (W)', '#1f77b4'),
               s(f'{t(topics.MEASUREMENT)}.q', 'Q (var)', '#ff7f0e'),
               s(f'{t(topics.COMMAND)}.p_ref', 'P_ref (W)', '#1f77b4', 'dashed'),
               s(f'{t(topics.COMMAND)}.q_ref', 'Q_ref (var)', '#ff7f0e', 'dashed')],
        y_axis_label='P (W), Q (var)', x_axis_label='time (s)', show_legend=True,
        legend_display='left', x_axis_val='timestamp'))
    u_cmd = fl.PlotPanel(title='Command u (V^2)', config=fl.PlotConfig(
        paths=[s(f'{t(topics.COMMAND)}.u_p', 'u_P (V^2)'),
               s(f'{t(topics.COMMAND)}.u_q', 'u_Q (V^2)')],
        y_axis_label='u (V^2)', x_axis_label='time (s)', show_legend=True,
        legend_display='left', x_axis_val='timestamp'))
    region = fl.PlotPanel(title='Achievable region from the measured state (outline per P column)',
                          config=fl.PlotConfig(
        paths=[s(f'{reg}.steady_q_hi[:]', 'steady state, top', '#f4a261', x=f'{reg}.column_p[:]'),
               s(f'{reg}.steady_q_lo[:]', 'steady state, bottom', '#f4a261', x=f'{reg}.column_p[:]'),
               s(f'{reg}.planned_q_hi[:]', 'with a plan (from plan_x0), top', '#5fae6e',
                 'dashed', x=f'{reg}.column_p[:]'),
               s(f'{reg}.planned_q_lo[:]', 'with a plan (from plan_x0), bottom', '#5fae6e',
                 'dashed', x=f'{reg}.column_p[:]'),
               s(f'{reg}.one_step_q_hi[:]', 'one step (sampled), top', '#1d4ed8',
                 x=f'{reg}.column_p[:]'),
               s(f'{reg}.one_step_q_lo[:]', 'one step (sampled), bottom', '#1d4ed8',
                 x=f'{reg}.column_p[:]'),
               s(f'{reg}.x0[1]', 'x0 (measured state)', '#000000', x=f'{reg}.x0[0]'),
               s(f'{reg}.x_ref[1]', 'setpoint in force', '#2ca02c', x=f'{reg}.x_ref[0]')],
        x_axis_val='currentCustom', x_axis_label='P_ref (W)', y_axis_label='Q_ref (var)',
        show_legend=True, legend_display='left'))
    rows = f'{t(view_topics.DECISIONS_TABLE)}.rows'
    table = fl.TablePanel(title='Decisions (newest first)', config=fl.TableConfig(topic_path=rows))
    raw = fl.RawMessagesPanel(title='Latest decision and its certificate',
                              config=fl.RawMessagesConfig(topic_path=t(topics.DECISIONS)))
    # the admission node's grid-envelope status (absolute /diagnostics, hardware_id = ns)
    diag = fl.DiagnosticsSummaryPanel(
        title='Grid envelope (admission diagnostics)', config=fl.DiagnosticsSummaryConfig(
            topic_to_render=view_topics.DIAGNOSTICS, hardware_id_filter=ns, sort_by_level=True))

    def col(*items):
        return fl.SplitContainer(direction='column',
                                 items=[fl.SplitItem(proportion=p, content=c) for p, c in items])
    return fl.SplitContainer(direction='row', items=[
        fl.SplitItem(proportion=3, content=col((2, u_plot), (1, vg_plot), (1, pq_plot),
                                               (1, u_cmd))),
        fl.SplitItem(proportion=2, content=col((2, region), (1, table), (1, raw),
                                               (0.5, diag))),
    ])


def _feeder_page(topic: str):
    import foxglove.layouts as fl

    def s(value, label, color=None, style=None):
        return fl.PlotSeries(value=value, label=label, color=color, line_style=style,
                             enabled=True, timestamp_method='receiveTime')
    by_bus = fl.PlotPanel(title='Bus voltages at the last solve (pu), by bus (table order)',
                          config=fl.PlotConfig(
        paths=[s(f'{topic}.buses[:].vm_pu', '|V| (pu)', '#1f77b4')],
        x_axis_val='index', x_axis_label='bus (index in the table)', y_axis_label='|V| (pu)',
        show_legend=True, legend_display='left'))
    extremes = fl.PlotPanel(title='Lowest and highest bus (pu) and the band', config=fl.PlotConfig(
        paths=[s(f'{topic}.highest_pu', 'highest bus', '#d62728'),
               s(f'{topic}.lowest_pu', 'lowest bus', '#1f77b4'),
               s(f'{topic}.band_max_pu', 'band max', '#7f7f7f', 'dashed'),
               s(f'{topic}.band_min_pu', 'band min', '#7f7f7f', 'dashed')],
        y_axis_label='|V| (pu)', x_axis_label='time (s)', show_legend=True,
        legend_display='left', x_axis_val='timestamp'))
    table = fl.TablePanel(title='Every bus at the last solve (name, pu, V line-to-line, slack)',
                          config=fl.TableConfig(topic_path=f'{topic}.buses'))
    return fl.SplitContainer(direction='row', items=[
        fl.SplitItem(proportion=3, content=fl.SplitContainer(direction='column', items=[
            fl.SplitItem(proportion=1, content=by_bus),
            fl.SplitItem(proportion=1, content=extremes)])),
        fl.SplitItem(proportion=2, content=table)])


def build_layout(namespaces=(topics.DEFAULT_NAMESPACE,), feeder_topic: str | None = None):
    """The layout (``foxglove.layouts.Layout``) for ``namespaces`` (one page or one tab each;
    with ``feeder_topic`` a ``feeder`` tab too)."""
    import foxglove.layouts as fl
    namespaces = list(namespaces)
    if not namespaces:
        raise ValueError('build_layout needs at least one namespace')
    if len(namespaces) == 1 and not feeder_topic:
        return fl.Layout(content=_page(namespaces[0]))
    tabs = [fl.TabItem(title=ns, content=_page(ns)) for ns in namespaces]
    if feeder_topic:
        tabs.append(fl.TabItem(title='feeder', content=_feeder_page(feeder_topic)))
    return fl.Layout(content=fl.TabContainer(tabs=tabs))


def layout_json(namespaces=(topics.DEFAULT_NAMESPACE,), feeder_topic: str | None = None) -> str:
    """The layout as indented JSON text (what ``layouts/inverter.json`` holds)."""
    return json.dumps(json.loads(build_layout(namespaces, feeder_topic).to_json()),
                      indent=1) + '\n'


_PATH_KEYS = ('value', 'xValuePath', 'topicPath', 'timestampPath', 'topicToRender',
              'diffTopicPath')
_TOPIC = re.compile(r'^(/[^.\[{]*)')


def layout_topics(layout: dict) -> set:
    """Every topic a layout (parsed JSON) refers to through a message path."""
    found = set()

    def walk(o):
        if isinstance(o, dict):
            for k, v in o.items():
                if k in _PATH_KEYS and isinstance(v, str) and v.startswith('/'):
                    found.add(_TOPIC.match(v).group(1))
                else:
                    walk(v)
        elif isinstance(o, list):
            for v in o:
                walk(v)
    walk(layout)
    return found


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='python -m inv_view.layout', description=__doc__.splitlines()[0])
    ap.add_argument('namespaces', nargs='*', default=[topics.DEFAULT_NAMESPACE])
    ap.add_argument('--feeder', nargs='?', const=view_topics.FEEDER_BUS_VOLTAGES, default=None,
                    metavar='TOPIC', help='add the feeder tab (bus voltages; default topic '
                    f'{view_topics.FEEDER_BUS_VOLTAGES})')
    args = ap.parse_args(argv)
    sys.stdout.write(layout_json(args.namespaces, args.feeder))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
