# nuPlan leaderboard image of the TE planner, layered on the devkit's own submission image.
#
# 1. In a nuplan-devkit clone:  docker build --network host -f Dockerfile.submission . -t nuplan-submission-base
# 2. Here (repository root):    docker build -f submission/Dockerfile . -t nuplan-evalservice-server:te-gameformer
#    (a leaderboard entry: --build-arg CHECKPOINT=<a nuPlan-trained state dict> --build-arg PLANNER=te_gameformer)
# 3. Test with the devkit's docker-compose.yml (image name above), then `evalai push` (see submission/README.md).
#
# The defaults are what `te-planner submission-check` runs through the same server outside Docker: the shipped
# Synth14 checkpoint with its preset (a model of synthetic scenes, not of nuPlan: the planner logs so).
ARG BASE=nuplan-submission-base
FROM ${BASE}

ARG CHECKPOINT=checkpoints/synth14_gameformer.pth
ARG PLANNER=te_gameformer_synth14
# The devkit's image holds torch 1.9 and pytorch-lightning 1.3.8. The model needs torch >= 2.0
# (scaled_dot_product_attention) and run_submission_planner.py imports pytorch_lightning, so both are upgraded; the
# CUDA 11.8 wheels bring their own CUDA runtime (TORCH_INDEX=https://download.pytorch.org/whl/cpu for a CPU image).
ARG TORCH_INDEX=https://download.pytorch.org/whl/cu118
ENV TE_PLANNER_HOME=/te_planner \
    TE_GAMEFORMER_CHECKPOINT=/te_planner/checkpoints/model.pth \
    TE_PLANNER_PRESET=${PLANNER}

RUN conda run -n nuplan pip install --index-url ${TORCH_INDEX} "torch>=2.0,<3" \
    && conda run -n nuplan pip install "pytorch-lightning>=2.0,<3" "torchmetrics>=1.0" "threadpoolctl>=3.1" \
       "defusedxml>=0.7"

COPY pyproject.toml README.md /te_planner/
COPY nuplan_te_planner /te_planner/nuplan_te_planner
COPY config /te_planner/config
COPY submission /te_planner/submission
COPY ${CHECKPOINT} /te_planner/checkpoints/model.pth

# The devkit's environment already holds numpy, shapely, scipy, hydra, grpcio and protobuf; --no-deps keeps its pins.
RUN conda run -n nuplan pip install --no-deps -e /te_planner

CMD ["/te_planner/submission/entrypoint.sh"]
