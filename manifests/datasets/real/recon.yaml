# A real RECON copy: `source` holds recon_release/jackal_*.hdf5. The rate is not in the files.
name: recon_real
format: recon
source: /data/recon
rate: 4.0
robot: ../../robots/jackal.yaml
camera: ../../cameras/recon_elp_640.yaml
pair_window: 12
