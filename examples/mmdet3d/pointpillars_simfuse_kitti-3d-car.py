# simfuse self-training of PointPillars on an unlabelled target domain (MMDetection3D 1.x).
#
# Built on mmdet3d's own `pointpillars_hv_secfpn_8xb6-160e_kitti-3d-car.py`: same model, anchors,
# voxelisation and augmentations; what changes is marked `# simfuse`. examples/mmdet3d/README.md
# explains every line; `tests_frameworks/test_mmdet3d_runner.py` trains it with the real
# mmengine Runner (CPU, a few iterations, two refreshes).
#
#   python tools/train.py examples/mmdet3d/pointpillars_simfuse_kitti-3d-car.py
#
# Data (KITTI layout, each converted by mmdet3d's own `tools/create_data.py kitti`):
#   source_root: the labelled source domain. Its gt database (kitti_dbinfos_train.pkl, cut from
#       velodyne_reduced) feeds the Object Memory (built once, README §0) and ObjectSample.
#   target_root: the target domain. Its labels, if any, are never trained on: ApplySimFuseEdits
#       replaces them by the refresh's pseudo labels (and raises before the first refresh).
_base_ = ['mmdet3d::pointpillars/pointpillars_hv_secfpn_8xb6-160e_kitti-3d-car.py']

custom_imports = dict(  # simfuse
    imports=[
        'simfuse.integrations.mmdet3d',           # SimFuseRefreshHook, ApplySimFuseEdits
        'simfuse.integrations.mmdet3d_pipeline',  # *WithWeights transforms
        'simfuse.integrations.mmdet3d_heads',     # SimFuseAnchor3DHead
    ],
    allow_failed_imports=False)

source_root = 'data/kitti/'
target_root = 'data/target/'
memory_dir = 'data/simfuse/kitti_car_memory'           # ObjectMemory.save (README §0)
simfuse_dir = 'work_dirs/pointpillars_simfuse/simfuse'  # refreshes; the hook writes, the transform reads
load_from = 'checkpoints/pointpillars_kitti_car_source.pth'  # the source-trained detector

class_names = ['Car']
metainfo = dict(classes=class_names)
point_cloud_range = [0, -39.68, -3, 69.12, 39.68, 1]
input_modality = dict(use_lidar=True, use_camera=False)
backend_args = None

# simfuse: box regression takes CMLR weights (method.md §4); classification and direction untouched
model = dict(bbox_head=dict(type='SimFuseAnchor3DHead'))

# source objects pasted into target scans weigh 1 (method.md §4)
db_sampler = dict(
    data_root=source_root,
    info_path=source_root + 'kitti_dbinfos_train.pkl',
    rate=1.0,
    prepare=dict(filter_by_difficulty=[-1], filter_by_min_points=dict(Car=5)),
    classes=class_names,
    sample_groups=dict(Car=15),
    points_loader=dict(
        type='LoadPointsFromFile', coord_type='LIDAR', load_dim=4, use_dim=4, backend_args=backend_args),
    backend_args=backend_args)

train_pipeline = [
    dict(type='LoadPointsFromFile', coord_type='LIDAR', load_dim=4, use_dim=4, backend_args=backend_args),
    dict(type='LoadAnnotations3D', with_bbox_3d=True, with_label_3d=True),
    dict(type='ApplySimFuseEdits', refresh_dir=simfuse_dir),                  # simfuse
    # simfuse: the target has no ground plane files (upstream: use_ground_plane=True)
    dict(type='ObjectSampleWithWeights', db_sampler=db_sampler, use_ground_plane=False),
    dict(type='RandomFlip3D', flip_ratio_bev_horizontal=0.5),
    dict(type='GlobalRotScaleTrans', rot_range=[-0.78539816, 0.78539816], scale_ratio_range=[0.95, 1.05]),
    dict(type='PointsRangeFilter', point_cloud_range=point_cloud_range),
    dict(type='ObjectRangeFilterWithWeights', point_cloud_range=point_cloud_range),  # simfuse
    dict(type='PointShuffle'),
    dict(type='Pack3DDetInputsWithWeights', keys=['points', 'gt_labels_3d', 'gt_bboxes_3d']),  # simfuse
]
test_pipeline = [
    dict(type='LoadPointsFromFile', coord_type='LIDAR', load_dim=4, use_dim=4, backend_args=backend_args),
    dict(
        type='MultiScaleFlipAug3D',
        img_scale=(1333, 800),
        pts_scale_ratio=1,
        flip=False,
        transforms=[
            dict(type='GlobalRotScaleTrans', rot_range=[0, 0], scale_ratio_range=[1., 1.],
                 translation_std=[0, 0, 0]),
            dict(type='RandomFlip3D'),
            dict(type='PointsRangeFilter', point_cloud_range=point_cloud_range)
        ]),
    dict(type='Pack3DDetInputs', keys=['points'])
]

target_train = dict(
    type='KittiDataset',
    data_root=target_root,
    ann_file='kitti_infos_train.pkl',
    data_prefix=dict(pts='training/velodyne_reduced'),
    modality=input_modality,
    metainfo=metainfo,
    box_type_3d='LiDAR',
    backend_args=backend_args)

train_dataloader = dict(
    _delete_=True,
    batch_size=6,
    num_workers=4,
    persistent_workers=True,  # the hook restarts the workers after each refresh
    sampler=dict(type='DefaultSampler', shuffle=True),
    dataset=dict(
        **target_train,
        pipeline=train_pipeline,
        test_mode=False,
        filter_empty_gt=False))  # simfuse: unlabelled target frames and frames without pseudo boxes stay

custom_hooks = [
    dict(
        type='SimFuseRefreshHook',
        memory_dir=memory_dir,
        out_dir=simfuse_dir,
        # the scan as the train pipeline has it after LoadAnnotations3D: the files of the dataset below,
        # read with the train pipeline's load_dim / use_dim
        load_points=dict(load_dim=4, use_dim=4),
        dataloader=dict(  # the target train split, un-shuffled, with the test pipeline
            batch_size=1,
            num_workers=2,
            persistent_workers=False,
            drop_last=False,
            sampler=dict(type='DefaultSampler', shuffle=False),
            dataset=dict(**target_train, pipeline=test_pipeline, test_mode=True)),
        refresh_epochs=[0],      # ST3D: UPDATE_PSEUDO_LABEL [0] ...
        refresh_interval=2,      # ... and every UPDATE_PSEUDO_LABEL_INTERVAL epochs (2 here, ST3D uses 2-4)
        score_thr=0.6,           # ST3D's POS_THRESH for cars
    ),
]

# self-training schedule: ST3D fine-tunes its source model for 30 epochs at lr 1.5e-3 (Adam one-cycle);
# here AdamW at that lr with a cosine decay over the epochs
lr = 0.0015
max_epochs = 30
optim_wrapper = dict(optimizer=dict(lr=lr))
param_scheduler = [
    dict(type='CosineAnnealingLR', T_max=max_epochs, eta_min=lr * 1e-2, begin=0, end=max_epochs, by_epoch=True,
         convert_to_iter_based=True)
]
train_cfg = dict(by_epoch=True, max_epochs=max_epochs, val_interval=2)

# evaluation on the target's labelled val split (when it has one)
val_dataloader = dict(dataset=dict(data_root=target_root))
test_dataloader = dict(dataset=dict(data_root=target_root))
val_evaluator = dict(ann_file=target_root + 'kitti_infos_val.pkl')
test_evaluator = dict(ann_file=target_root + 'kitti_infos_val.pkl')
