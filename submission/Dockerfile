# nuPlan leaderboard image of the TE planner, layered on the devkit's own submission image.
#
# 1. In a nuplan-devkit clone:  docker build --network host -f Dockerfile.submission . -t nuplan-submission-base
# 2. Here (repository root):    docker build -f submission/Dockerfile --build-arg CHECKPOINT=checkpoints/gameformer_planner.pth \
#                                  . -t nuplan-evalservice-server:te-gameformer
# 3. Test with the devkit's docker-compose.yml (image name above), then `evalai push` (see submission/README.md).
ARG BASE=nuplan-submission-base
FROM ${BASE}

ARG CHECKPOINT=checkpoints/gameformer_planner.pth
# Test14-random thresholds by default; pick another preset with --build-arg PLANNER=te_gameformer_test14_hard.
ARG PLANNER=te_gameformer
ENV TE_PLANNER_HOME=/te_planner \
    TE_GAMEFORMER_CHECKPOINT=/te_planner/checkpoints/model.pth \
    TE_PLANNER_PRESET=${PLANNER}

COPY pyproject.toml README.md /te_planner/
COPY nuplan_te_planner /te_planner/nuplan_te_planner
COPY config /te_planner/config
COPY submission /te_planner/submission
COPY ${CHECKPOINT} /te_planner/checkpoints/model.pth

# The devkit's environment already holds torch, numpy, shapely, scipy and hydra; --no-deps keeps its pins.
RUN conda run -n nuplan pip install --no-deps -e /te_planner

CMD ["/te_planner/submission/entrypoint.sh"]
