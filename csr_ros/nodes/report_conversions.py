"""Conversions of the unshuffle phase's results to csr_msgs: ChangeReport (with its MatchedObject rows) and
RearrangementPlan (with its ObjectPlan rows). The pieces they are made of are in conversions.py.
"""

from __future__ import annotations

from csr_msgs.msg import ChangeReport as ChangeReportMsg
from csr_msgs.msg import MatchedObject
from csr_msgs.msg import ObjectPlan as ObjectPlanMsg
from csr_msgs.msg import RearrangementPlan as RearrangementPlanMsg
from std_msgs.msg import Header

from csr_ros.core.change_detection import ChangeReport
from csr_ros.core.planner import RearrangementPlan
from csr_ros.nodes.conversions import floor_pose_to_msg, point_to_msg


def change_report_to_msg(
    report: ChangeReport, header: Header, episode_id: str, walkthrough_revision: int, unshuffle_revision: int
) -> ChangeReportMsg:
    return ChangeReportMsg(
        header=header,
        episode_id=episode_id,
        walkthrough_revision=int(walkthrough_revision),
        unshuffle_revision=int(unshuffle_revision),
        object_match_threshold=float(report.object_match_threshold),
        moved_threshold=float(report.moved_threshold),
        method=report.method,
        matches=[
            MatchedObject(
                walkthrough_node_id=m.walkthrough_node,
                unshuffle_node_id=m.unshuffle_node,
                object_similarity=float(m.object_similarity),
                scene_similarity=float(m.scene_similarity),
                moved=bool(m.moved),
                evidence=m.evidence,
                positions_valid=m.walkthrough_position is not None and m.unshuffle_position is not None,
                walkthrough_position=point_to_msg(m.walkthrough_position),
                unshuffle_position=point_to_msg(m.unshuffle_position),
                displacement_m=float(m.displacement),
                walkthrough_place_views=int(m.walkthrough_place_views),
                unshuffle_place_views=int(m.unshuffle_place_views),
                walkthrough_free_views=int(m.walkthrough_free_views),
                unshuffle_free_views=int(m.unshuffle_free_views),
            )
            for m in report.matches
        ],
        unmatched_walkthrough_node_ids=sorted(report.unmatched_walkthrough),
        unmatched_unshuffle_node_ids=sorted(report.unmatched_unshuffle),
        gone_walkthrough_node_ids=sorted(report.gone),
        appeared_unshuffle_node_ids=sorted(report.appeared),
    )


def rearrangement_plan_to_msg(
    plan: RearrangementPlan, header: Header, episode_id: str
) -> RearrangementPlanMsg:
    objects = [
        ObjectPlanMsg(
            walkthrough_node_id=o.walkthrough_node,
            unshuffle_node_id=o.unshuffle_node,
            reachable=o.reachable,
            reason=o.reason,
            pickup_state=o.pickup_state if o.pickup_state is not None else 0,
            place_state=o.place_state if o.place_state is not None else 0,
            actions_to_object=list(o.actions_to_object),
            actions_to_goal=list(o.actions_to_goal),
            pickup_position_valid=o.pickup_position is not None,
            pickup_position=point_to_msg(o.pickup_position),
            place_position_valid=o.place_position is not None,
            place_position=point_to_msg(o.place_position),
            pickup_pose_valid=o.pickup_pose is not None,
            pickup_pose=floor_pose_to_msg(o.pickup_pose),
            place_pose_valid=o.place_pose is not None,
            place_pose=floor_pose_to_msg(o.place_pose),
        )
        for o in plan.objects
    ]
    return RearrangementPlanMsg(
        header=header,
        episode_id=episode_id,
        start_state=plan.start_state,
        objects=objects,
        actions=list(plan.actions),
    )
