default: synth-mini

# Datasets the `normals` pipeline knows. Add your own in another file and pass it with --manifest FILE
# (merged over this one: an entry of the same name replaces this file's).
#
# kind pcpnet_dir: a folder of PCPNet files (X.xyz, X.normals, X.pidx) and list files. `train` names the training
# list files (`[]`: a test-only dataset, whose `params: {predict: {model: NAME}}` names the dataset whose network
# predicts it); `test` maps table columns, in table order, to list files (default the PCPNet columns None / 0.12% /
# 0.6% / 1.2% / Striped / Gradient and their lists). `checksums` (file -> sha256) are verified when the files are read.
# `paper_block` (any kind): the block of the paper's tables whose quoted rows the report shows beside the dataset's
# (PCPNet, FamousShape or SceneNN).
datasets:
  pcpnet:
    kind: pcpnet_dir
    description: the official PCPNet benchmark (Guerrero et al. 2018), from its download
    root: ${PCPNET_ROOT}
    hint: set PCPNET_ROOT to the folder of the official PCPNet download (the one holding testset_all.txt)
    paper_block: PCPNet
    train: [trainingset_whitenoise.txt]
    test:
      None: testset_no_noise.txt
      "0.12%": testset_low_noise.txt
      "0.6%": testset_med_noise.txt
      "1.2%": testset_high_noise.txt
      Striped: testset_vardensity_striped.txt
      Gradient: testset_vardensity_gradient.txt
    checksums:
      armadillo100k.xyz: 48cbcc442538bcd037471c3cf97dd25bfbbd6d02051986997cf1790daca858ea
      armadillo100k.normals: 84e6349df3c3c736dada8939066bc3809e0e332826403f9778edce6765b0bdd1
      armadillo100k.pidx: 93822252eaa15678bec0db8ea79a8c8e645656bab32459fed5a61270d3bf3c55

  # Test only, predicted by the network trained on pcpnet (Table 1's second and third blocks). FamousShape: famous
  # meshes put through the PCPNet protocol (from SHS-Net); SceneNN: real indoor depth scans, clean and noisy. List
  # names as SHS-Net's run.py names them.
  famous:
    kind: pcpnet_dir
    description: FamousShape (Li et al., SHS-Net), test only
    root: ${FAMOUS_ROOT}
    hint: set FAMOUS_ROOT to the FamousShape folder (its .xyz/.normals/.pidx files and testset_noise_clean.txt ...)
    paper_block: FamousShape
    train: []
    test:
      None: testset_noise_clean.txt
      "0.12%": testset_noise_low.txt
      "0.6%": testset_noise_med.txt
      "1.2%": testset_noise_high.txt
      Striped: testset_density_stripe.txt
      Gradient: testset_density_gradient.txt
    params:
      predict: {model: pcpnet}

  scenenn:
    kind: pcpnet_dir
    description: SceneNN depth scans (Hua et al. 2016), test only
    root: ${SCENENN_ROOT}
    hint: set SCENENN_ROOT to the SceneNN folder (its .xyz/.normals/.pidx files and testset_SceneNN_clean.txt ...)
    paper_block: SceneNN
    train: []
    test:
      Clean: testset_SceneNN_clean.txt
      Noise: testset_SceneNN_noise.txt
    params:
      predict: {model: pcpnet}

  # The PCPNet protocol on the project's procedural shapes: 100k points; train = 9 shapes x {clean, 3 noise levels};
  # test = the six table columns with PCPNet's list structure (16 shapes + 3 analytic; density variants for meshes).
  synth:
    kind: generated
    description: PCPNet-protocol benchmark of the procedural shape library
    points: 100000
    seed: 0
    paper_block: PCPNet

  # For choosing settings (patch reach, schedules) without looking at synth's test clouds: six of synth's nine
  # training shapes to train on, the other three as its test columns. Its clouds are synth's clouds of those names
  # (same points and seed), so their stores are shared.
  synth-val:
    kind: generated
    description: validation split of synth's training shapes (6 train, 3 held out), for choosing settings
    points: 100000
    seed: 0
    paper_block: PCPNet
    train: [machined_part, blob, cross_boxes, ellipsoid, torus, wavy_sheet]
    test: [torus_knot, gear, cup]
    analytic: []

  # Ridged detail that PCPNet's training lists lack (stages/synth/shapes.py, role extra; reports/synth-val-ridged):
  # synth-val's split with the grooved drum added to its training shapes, and a test-only block of another ridged
  # shape, held out from both, that synth-val's networks and this one are tested on.
  synth-val-ridged:
    kind: generated
    description: synth-val with the grooved drum among its training shapes
    points: 100000
    seed: 0
    paper_block: PCPNet
    train: [machined_part, blob, cross_boxes, ellipsoid, torus, wavy_sheet, grooved_drum]
    test: [torus_knot, gear, cup]
    analytic: []

  ridged-val:
    kind: generated
    description: a held-out ridged shape in the six columns, for choosing whether to train on ridged detail
    points: 100000
    seed: 0
    paper_block: PCPNet
    train: []
    test: [scalloped_prism]
    analytic: []
    params:
      predict: {model: synth-val}

  # synth with the grooved drum among its training shapes; its test clouds are synth's.
  synth-ridged:
    kind: generated
    description: synth with the grooved drum among its training shapes
    points: 100000
    seed: 0
    paper_block: PCPNet
    train: [machined_part, blob, torus_knot, cross_boxes, ellipsoid, torus, gear, cup, wavy_sheet, grooved_drum]

  # The same structure at 20k points with fewer shapes: the quick default job and what tests use.
  synth-mini:
    kind: generated
    description: small PCPNet-protocol benchmark for the quick main job
    points: 20000
    pidx: 1000
    seed: 0
    paper_block: PCPNet
    params:
      queries: {pool: 2000}
      pretrained: {model: ours_n_cpu_ridged_synth}   # the shipped network's row beside the one the main job trains
    train: [machined_part, blob, cross_boxes, torus]
    test: [ball, d20, star_prism_sharp, pipe_bent, superquadric_boxy]
    analytic: [sphere_analytic]
