# How much of a reach target's 3-D position does one RGB frame hold? From `llarva demos --task
# reach_target --control keyframe` folders (training, held out): the named sphere's pixel centre and
# pixel count (grounding.json) against the keyframe's position (annotations.json), fitted by a cubic
# polynomial (least squares) and by 5 nearest neighbours, with and without the pixel count.
#   python3 research/depth_from_size.py TRAIN_DIR HELD_OUT_DIR   (numpy)
import json, re, sys
import numpy as np
def load(root):
    g={f['image']:f for f in json.load(open(f'{root}/grounding.json'))}
    X=[];Y=[]
    for a in json.load(open(f'{root}/annotations.json')):
        task=re.search(r'The task is "([^"]+)"',a['conversations'][0]['value']).group(1)
        col=task.split()[2]
        fr=g.get(a['image'])
        if fr is None: continue
        hit=[o for o in fr['objects'] if o['name'].split()[0]==col]
        if len(hit)!=1: continue
        o=hit[0]
        act=json.loads(a['conversations'][1]['value'].split('The next action step: ')[1])
        X.append([o['x'],o['y'],o['pixels']]); Y.append(act[:3])
    return np.array(X),np.array(Y)
Xt,Yt=load(sys.argv[1]); Xe,Ye=load(sys.argv[2])
print(len(Xt),len(Xe))
def feats(X,use_area=True):
    u,v,a=X[:,0]/128,X[:,1]/128,X[:,2]
    cols=[np.ones_like(u)]
    base=[u,v]+([1/np.sqrt(a)] if use_area else [])
    # cubic polynomial
    import itertools
    for d in range(1,4):
        for c in itertools.combinations_with_replacement(range(len(base)),d):
            cols.append(np.prod([base[i] for i in c],axis=0))
    return np.stack(cols,1)
for ua in [False,True]:
    F=feats(Xt,ua); W,*_=np.linalg.lstsq(F,Yt,rcond=None)
    P=feats(Xe,ua)@W; e=np.linalg.norm(P-Ye,axis=1)
    print('area' if ua else 'pixel only', 'median err %.1f cm, within 4 cm %.0f %%'%(100*np.median(e),100*np.mean(e<0.04)))
# kNN
for ua in [False,True]:
    Ft=Xt[:,:3].copy(); Fe=Xe[:,:3].copy()
    if not ua: Ft[:,2]=0; Fe[:,2]=0
    else: Ft[:,2]=128/np.sqrt(Ft[:,2]); Fe[:,2]=128/np.sqrt(Fe[:,2])
    d=((Fe[:,None,:]-Ft[None])**2).sum(-1); idx=np.argsort(d,1)[:,:5]
    P=Yt[idx].mean(1); e=np.linalg.norm(P-Ye,axis=1)
    print('knn','area' if ua else 'pixel only', 'median err %.1f cm, within 4 cm %.0f %%'%(100*np.median(e),100*np.mean(e<0.04)))
